"""``python -m benchmarks run|report|list`` (also ``ppobr bench ...``).

    python -m benchmarks run --suite paper --scale smoke [--results DIR] [--jobs 2]
                             [--tasks T ...] [--methods M ...] [--seeds N] [--seed-start N]
                             [--backend local|ray] [--address ray://host:10001]
    python -m benchmarks report RESULTS_DIR
    python -m benchmarks park RESULTS_DIR
    python -m benchmarks summary RESULTS_DIR [RESULTS_DIR ...]
    python -m benchmarks list
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description="ppobr's benchmark suite")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a suite (skips finished runs)")
    r.add_argument("--suite", default="paper")
    r.add_argument("--scale", default="smoke")
    r.add_argument("--results", default=None,
                   help="results directory (default benchmarks/results/_work/<suite>-<scale>)")
    r.add_argument("--jobs", type=int, default=2, help="runs in parallel (local backend)")
    r.add_argument("--tasks", nargs="*", default=None)
    r.add_argument("--methods", nargs="*", default=None)
    r.add_argument("--seeds", type=int, default=None, help="override the scale's seed count")
    r.add_argument("--seed-start", type=int, default=1,
                   help="first seed: runs seeds N ... N + count - 1 (fresh seeds for a re-test)")
    r.add_argument("--backend", default="local", choices=["local", "ray"])
    r.add_argument("--address", default=None, help="Ray cluster address (with --backend ray)")
    r.add_argument("--timeout", type=float, default=None, help="seconds per run before it counts as crashed")
    r.add_argument("--retry-crashed", action="store_true", help="run crashed runs again")
    r.add_argument("--population", type=int, default=10,
                   help="at most this many single-agent runs of one task per process, trained as a "
                        "population (stacked parameters, batched updates); 1 runs each alone")
    r.add_argument("--no-report", action="store_true", help="do not write the report afterwards")
    r.add_argument("--read-with", nargs="*", default=(), metavar="DIR",
                   help="sibling results directories (names beside --results, same suite and scale) whose "
                        "runs this directory's report reads too; runs finished there are not run again")
    rep = sub.add_parser("report", help="write RESULTS/report.md and RESULTS/figures/")
    rep.add_argument("results")
    rep.add_argument("-o", "--output", default=None)
    sm = sub.add_parser("summary",
                        help="one Markdown table: each method vs what it is compared against, over results dirs")
    sm.add_argument("results", nargs="+")
    sm.add_argument("--links-from", default=None, metavar="DIR",
                    help="the directory of the page the table goes into: each row links to its runs, relative to it")
    pk = sub.add_parser("park", help="pack RESULTS' unfinished, checkpointed runs into RESULTS/parked/ "
                                     "(ignored by git) and onto the side branch 'parked' (replaced, never "
                                     "appended to); push it and a run in a fresh clone resumes them")
    pk.add_argument("results")
    sub.add_parser("list", help="suites, tasks and methods")
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))

    from benchmarks import suites

    try:
        if args.cmd == "list":
            for s in suites.SUITES.values():
                print(f"suite {s.name}: {s.description}")
                print(f"  tasks: {', '.join(s.tasks)}")
                for kind, ms in s.methods.items():
                    print(f"  {kind} methods: {', '.join(ms)}")
            print("methods (role; compared against):")
            for m in suites.METHODS.values():
                versus = f"; vs {', '.join(m.versus)}" if m.versus else "; the reference"
                print(f"  {m.name} [{m.family}, {m.role}{versus}]"
                      f"  {m.description}")
            return 0
        if args.cmd == "run":
            from benchmarks.runner import run_specs

            specs = suites.expand(args.suite, args.scale, args.tasks, args.methods, args.seeds,
                                  args.seed_start)
            results = args.results or f"benchmarks/results/_work/{args.suite}-{args.scale}"
            summaries = run_specs(specs, results, jobs=args.jobs, backend=args.backend,
                                  address=args.address, timeout=args.timeout,
                                  retry_crashed=args.retry_crashed, population=args.population,
                                  read_with=args.read_with)
            crashed = [s for s in summaries if s["status"] != "ok"]
            print(f"{len(summaries) - len(crashed)} ok, {len(crashed)} crashed; results in {results}")
            if not args.no_report:
                from benchmarks.report import build_report

                print(f"report: {build_report(results)}")
            return 1 if crashed else 0
        if args.cmd == "summary":
            from benchmarks.report import summary_table

            print(summary_table(args.results, args.links_from), end="")
            return 0
        if args.cmd == "park":
            from benchmarks.runner import park

            parked = park(args.results)
            for path in parked:
                print(f"parked {path}")
            print(f"{len(parked)} unfinished runs parked in {args.results}/parked and on the branch "
                  "'parked' (git push --force origin parked carries them)")
            return 0
        if args.cmd == "report":
            from benchmarks.report import build_report

            print(f"report: {build_report(args.results, args.output)}")
            return 0
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 2


if __name__ == "__main__":
    sys.exit(main())
