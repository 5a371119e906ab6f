"""Whole-process speed of ppobr against each generic-spaces task's peer, side by side.

    python -m benchmarks.generic_speed [--repeats 3] [--tasks DoorKey-5x5 ...] [--out PATH]

For every task of the generic suites (``benchmarks/suites.py``: generic-dict, generic-memory,
generic-masked, generic-pixels), each ppobr method and the task's peer (SB3 / sb3-contrib, run
by ``benchmarks.peers``) train for the same env steps, each in a fresh interpreter, started by
this script and timed from start to exit (imports, env construction, training, the last
checkpoint: what a user waits for). The commands are the suite's own (``RunSpec.command``), with
the budget shortened to the task's ``STEPS`` here. The runs alternate (ppobr, peer, ppobr, peer,
...), so a change in the machine's load falls on both sides; the table reports each side's
median over ``--repeats`` and the peer's median over ppobr's (> 1: ppobr is faster). With
``--out PATH`` it writes a record (``benchmarks/records.py``); without, it prints only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import records
from benchmarks.suites import expand

ROOT = Path(__file__).resolve().parent.parent
GENERIC = ("generic-masked", "generic-memory", "generic-dict", "generic-pixels")  # quickest first
# env steps per timed run: long enough that training dominates, short enough for 2 cores
# (sb3-contrib's RecurrentPPO runs about 60 steps/s here, CarRacing's CNN a few hundred)
STEPS = {"DoorKey-5x5": 20_480, "PointMaze-UMaze-dense": 20_480, "PositionOnlyCartPole": 4_096,
         "MaskedChoice": 20_480, "CarRacing": 4_096}
# the ppobr methods timed by default: the suites' PPO at ppobr's preset and at SB3's
# hyperparameters (the same rollout and update sizes as the peer), and the LSTM against
# RecurrentPPO (a schedule other than the constant changes the update, not the work per step)
DEFAULT_METHODS = {"MaskedChoice": ("ppo", "ppo-sb3hp"), "DoorKey-5x5": ("ppo", "ppo-sb3hp"),
                   "PositionOnlyCartPole": ("ppo-lstm",), "PointMaze-UMaze-dense": ("ppo", "ppo-sb3hp"),
                   "CarRacing": ("ppo",)}


def _argv(command: list[str]) -> list[str]:
    if command[0] == "ppobr":
        return [sys.executable, "-m", "ppobr.cli", *command[1:]]
    return [sys.executable, *command[1:]]


def _budget(command: list[str], steps: int) -> list[str]:
    i = command.index("--total-timesteps")
    return [*command[: i + 1], str(steps), *command[i + 2:]]


def timed(command: list[str]) -> float:
    """Seconds from starting ``command`` in a fresh interpreter to its exit (raises on failure)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [a.replace("@RUN@", str(Path(tmp) / "run")) for a in command]
        t0 = time.perf_counter()
        res = subprocess.run(_argv(cmd), cwd=ROOT, capture_output=True, text=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
        wall = time.perf_counter() - t0
    if res.returncode != 0:
        tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"{' '.join(command)} exited {res.returncode}: {tail[0]}")
    return wall


def pairs(tasks: list[str] | None = None) -> list[tuple[str, str, str, list[str], list[str]]]:
    """``(task, method, peer, ppobr command, peer command)`` for every ppobr method of the
    generic suites against its task's peer (seed 1, the budget of ``STEPS``)."""
    out = []
    for suite in GENERIC:
        specs = {(s.task.name, s.method.name): s for s in expand(suite, "small", seeds=1)}
        peers = {t: m for (t, m), s in specs.items() if s.method.runner == "sb3"}  # one per task
        for (task, method), spec in specs.items():
            if (tasks and task not in tasks) or spec.method.runner == "sb3" or task not in peers:
                continue
            peer = peers[task]
            steps = STEPS[task]
            out.append((task, method, peer, _budget(spec.command("@RUN@"), steps),
                        _budget(specs[(task, peer)].command("@RUN@"), steps)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--tasks", nargs="+", choices=sorted(STEPS), default=None)
    p.add_argument("--methods", nargs="+", default=None, help="ppobr methods to time (default: all)")
    records.add_out_argument(p)
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats={args.repeats} must be >= 1")
    rows, peer_times = [], {}
    for task, method, peer, ours_cmd, peer_cmd in pairs(args.tasks):
        if method not in (args.methods or DEFAULT_METHODS[task]):
            continue
        ours = []
        for _ in range(args.repeats):
            ours.append(timed(ours_cmd))
            if len(peer_times.setdefault((task, peer), [])) < args.repeats:
                peer_times[(task, peer)].append(timed(peer_cmd))
        theirs = peer_times[(task, peer)]
        row = {"task": task, "steps": STEPS[task], "method": method, "peer": peer,
               "ppobr_s": round(statistics.median(ours), 2), "peer_s": round(statistics.median(theirs), 2),
               "ppobr_runs": [round(x, 2) for x in ours], "peer_runs": [round(x, 2) for x in theirs]}
        row["peer_over_ppobr"] = round(row["peer_s"] / row["ppobr_s"], 2)
        rows.append(row)
        print(f"{task} {method}: {row['ppobr_s']} s, {peer}: {row['peer_s']} s, "
              f"ratio {row['peer_over_ppobr']}", file=sys.stderr, flush=True)
        if args.out:  # after every pair: a run cut short keeps the pairs it finished
            _write(args.out, rows, args.repeats)
    print(_table(rows))
    return 0


def _table(rows: list[dict]) -> str:
    lines = ["| task | steps | ppobr method | median (s) | peer | median (s) | peer / ppobr |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['task']} | {r['steps']:,} | {r['method']} | {r['ppobr_s']} | {r['peer']} | {r['peer_s']} | "
              f"{r['peer_over_ppobr']}x |" for r in rows]
    return "\n".join(lines)


def _write(out: str, rows: list[dict], repeats: int) -> None:
    records.write_record(out, records.make_record("generic_speed", rows, command=sys.argv, repeats=repeats),
                         _table(rows))


if __name__ == "__main__":
    sys.exit(main())
