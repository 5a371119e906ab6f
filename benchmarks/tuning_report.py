"""``DIR/report.md`` and ``DIR/report.json`` of the tuning question (:mod:`benchmarks.tuning`), from
the files of DIR alone: ``tuning.json`` (the settings and each arm's re-run config), the studies'
``best.json`` and the re-runs' summaries (``DIR/rerun/summaries``).

Two tests of the final return over the fresh seeds, each a two-sided Mann-Whitney U, p raw and
Holm-adjusted over the two, with ``ppobr compare``'s verdict (win / loss at Holm p < 0.05, tie
above, inconclusive where the seeds cannot reach p < 0.05):

1. ``ppobr-default`` against ``ppo``: does PPO-BR at its defaults match a tuned constant?
2. ``ppobr`` against ``ppo``: does tuning PPO-BR beat tuning the constant?

The table of the arms (final return, IQM with its bootstrap CI, convergence, variance), the power
line and the learning-curve figure are ``ppobr compare``'s (:mod:`ppobr.experiments.compare_report`).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

from ppobr.experiments import compare_report as cr
from ppobr.experiments import stats

ARMS = ("ppo", "ppobr-default", "ppobr")
"""The re-run arms; the first is the baseline of both tests."""
STUDY_OF = {"ppo": "ppo", "ppobr-default": "ppo", "ppobr": "ppobr"}
"""Which study's best trial gives an arm its PPO hyperparameters."""
QUESTIONS = (("ppobr-default", "Does PPO-BR at its defaults match a tuned constant?"),
             ("ppobr", "Does tuning PPO-BR beat tuning the constant?"))
SETTINGS_FILE = "tuning.json"
ANSWERS = {
    "ppobr-default": {"tie": "no difference found between PPO-BR at its defaults and the tuned constant "
                             "(a tie is not a proof of equality: the power line says what the seeds can find)",
                      "win": "PPO-BR at its defaults beats the tuned constant",
                      "loss": "PPO-BR at its defaults falls short of the tuned constant",
                      "inconclusive": "not answered: too few finished runs"},
    "ppobr": {"tie": "no difference found between tuned PPO-BR and the tuned constant",
              "win": "tuning PPO-BR beats tuning the constant",
              "loss": "tuning the constant beats tuning PPO-BR",
              "inconclusive": "not answered: too few finished runs"},
}


def read_state(out: Path) -> dict[str, Any]:
    path = Path(out) / SETTINGS_FILE
    if not path.is_file():
        raise ValueError(f"{out} holds no tuning study ({SETTINGS_FILE} is missing); start one with "
                         "python -m benchmarks.tuning run ... --out DIR")
    return json.loads(path.read_text())


def seeds_of(settings: dict[str, Any]) -> list[int]:
    return list(range(settings["seed_start"], settings["seed_start"] + settings["seeds"]))


def read_best(out: Path, study: str) -> dict[str, Any] | None:
    path = Path(out) / f"tune-{study}" / "best.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _mean(values: list[float]) -> str:
    return cr._fmt(statistics.fmean(values), 2) if values else "–"


def _arm_rows(state: dict[str, Any], out: Path) -> list[str]:
    lines = ["| arm | schedule re-run | PPO hyperparameters (and the flags every run gets) | from | trials "
             "(complete / pruned / failed) | best trial's return |", "|---|---|---|---|---|---|"]
    for arm in ARMS:
        cfg = state.get("arms", {}).get(arm)
        best = read_best(out, STUDY_OF[arm])
        if cfg is None:
            counts = (best or {}).get("trials", {})
            done = counts.get("complete", 0) + counts.get("pruned", 0) >= state["settings"]["trials"]
            why = f"tune-{STUDY_OF[arm]} " + ("done, its re-runs not started" if done else "unfinished")
            lines.append(f"| `{arm}` | not yet chosen ({why}) | – | – | – | – |")
            continue
        counts = (best or {}).get("trials", {})
        trials = (f"{counts.get('complete', 0)} / {counts.get('pruned', 0)} / {counts.get('fail', 0)}"
                  if arm != "ppobr-default" else "none of its own")
        value = cr._fmt(best["value"]) if best and arm != "ppobr-default" else "–"
        lines.append(f"| `{arm}` | `{cfg['schedule']}` | `{' '.join(cfg['passthrough']) or '(defaults)'}` | "
                     f"tune-{cfg['study']} trial {cfg['trial']} | {trials} | {value} |")
    return lines


def _shown(out: Path) -> str:
    """DIR as the report names it: relative to the working directory where it lies inside it, so
    that a committed report does not carry the machine's absolute path."""
    try:
        return out.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return str(out)


def _commands(state: dict[str, Any]) -> list[str]:
    """How each arm's re-runs are run by hand (the summaries hold each run's exact command)."""
    s, arms = state["settings"], state.get("arms", {})
    seeds = seeds_of(s)
    lines = []
    if "ppo" in arms and "ppobr-default" in arms and arms["ppo"]["passthrough"] == arms["ppobr-default"]["passthrough"]:
        lines.append(f"- `ppo` and `ppobr-default` (one set of hyperparameters): `ppobr compare --env {s['env']} "
                     f"--schedules {arms['ppo']['schedule']} ppobr --seeds {len(seeds)} --seed-start {seeds[0]} "
                     f"--total-timesteps {s['total_timesteps']} --out DIR {' '.join(arms['ppo']['passthrough'])}`")
    for arm in ARMS:
        if arm in arms:
            lines.append(f"- `{arm}`, seed N ({seeds[0]}-{seeds[-1]}): `ppobr train --env {s['env']} --schedule "
                         f"{arms[arm]['schedule']} --total-timesteps {s['total_timesteps']} --seed N "
                         f"{' '.join(arms[arm]['passthrough'])}`")
    return ["## Re-running it", "", *lines, ""] if lines else []


def build_tuning_report(out: str | Path) -> Path:
    """Write ``out/report.md`` (+ ``report.json``, ``figures/``) from the files of ``out``."""
    out = Path(out)
    state = read_state(out)
    s = state["settings"]
    seeds = seeds_of(s)
    task = state["task"]
    runs = cr._load(out / "rerun", [task], list(ARMS), seeds)[task]
    ok = {a: cr._ok(runs[a]) for a in ARMS}
    scale = stats.ReturnScale.of([r.get("initial_return") for r in ok["ppo"]], [r["final_return"] for r in ok["ppo"]])
    meas = {a: cr._measures(ok[a], scale) for a in ARMS}
    tests = []
    for arm, _ in QUESTIONS:
        x, y = meas[arm]["final return"], meas["ppo"]["final return"]
        p, why = stats.mann_whitney_test(x, y, cr.ALPHA)
        tests.append(cr.MeasureTest(s["env"], arm, "final return", x, y, True, p, why))
    for t, q in zip(tests, stats.holm([t.p for t in tests])):
        t.p_adj = q
    finals = meas["ppo"]["final return"]
    lines = [f"# The tuning question on {s['env']} ({s['total_timesteps']:,} steps)", "",
             f"Two Optuna studies (`ppobr tune`), the same budget for each: {s['trials']} finished trials "
             f"(complete or pruned), sampler `{s['sampler']}`, pruner `{s['pruner']}`, every trial at seed "
             f"{s['trial_seed']}. Study `ppo` searches the constant clip's epsilon with the PPO hyperparameters, "
             "study `ppobr` searches PPO-BR's lambda1, lambda2 and tau (`temperature`) with the same PPO "
             "hyperparameters. Arm `ppobr-default` is PPO-BR at its defaults (`--schedule ppobr`) with study "
             f"`ppo`'s best PPO hyperparameters. Each arm is re-run on {len(seeds)} fresh seeds "
             f"({seeds[0]}-{seeds[-1]}, none of them a trial's)"
             + (f"; every run also gets `{' '.join(s['extra'])}`" if s["extra"] else "") + ".", "",
             "## The arms", "", *_arm_rows(state, out), "",
             f"## {len(seeds)} fresh seeds", "", *cr._env_table(task, [(a, a) for a in ARMS], ok, meas),
             "", "## The two tests", "",
             "Final return, two-sided Mann-Whitney U over the seeds, each arm against `ppo`; p raw and "
             f"Holm-adjusted over these {sum(t.p is not None for t in tests)} tests; win / loss at Holm p < "
             f"{cr.ALPHA}, tie above, inconclusive where the seeds cannot reach p < {cr.ALPHA}.", "",
             "| question | arm | mean | `ppo` mean | p | Holm p | verdict | answer |",
             "|---|---|---|---|---|---|---|---|"]
    for t, (arm, question) in zip(tests, QUESTIONS):
        verdict = t.verdict + (f" ({t.why})" if t.why else "")
        lines.append(f"| {question} | `{arm}` | {_mean(t.x)} | {_mean(t.y)} | {cr._p(t.p)} | {cr._p(t.p_adj)} | "
                     f"{verdict} | {ANSWERS[arm][t.verdict]} |")
    lines += ["", cr._power_line(len(finals), min(len(ok[a]) for a in ARMS),
                                 statistics.stdev(finals) if len(finals) > 1 else None, len(tests))]
    crashed = sum(len(runs[a]) - len(ok[a]) for a in ARMS)
    missing = sum(len(seeds) - len(runs[a]) for a in ARMS)
    if crashed or missing:
        lines += ["", f"Not counted: {crashed} crashed and {missing} not run yet (see rerun/summaries/)."]
    if any(ok[a] for a in ARMS):
        figure = cr._figure(task, [(a, a) for a in ARMS], ok, out / "figures")
        lines += ["", f"![{task}]({figure})"]
    lines += ["", *_commands(state)]
    lines += ["Made by `python -m benchmarks.tuning run` (each stage: `--stage S`); this page by "
              f"`python -m benchmarks.tuning report {_shown(out)}`."]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    record = {"env": s["env"], "settings": s, "seeds": seeds,
              "arms": {a: {**state["arms"].get(a, {}), "seeds": [r["seed"] for r in ok[a]],
                           "final_returns": meas[a]["final return"],
                           "mean": statistics.fmean(meas[a]["final return"]) if ok[a] else None,
                           "std": statistics.stdev(meas[a]["final return"]) if len(ok[a]) > 1 else None,
                           "iqm": stats.iqm(meas[a]["final return"]) if ok[a] else None,
                           "iqm_ci": list(stats.stratified_bootstrap_ci({task: meas[a]["final return"]})[1:])
                           if ok[a] else None,
                           "crashed": len(runs[a]) - len(ok[a])} for a in ARMS},
              "tests": [{"question": q, "arm": t.method, "against": "ppo", "measure": t.measure,
                         "test": t.test, "p": t.p, "p_holm": t.p_adj, "verdict": t.verdict, "why": t.why}
                        for t, (_, q) in zip(tests, QUESTIONS)]}
    (out / "report.json").write_text(json.dumps(record, indent=2) + "\n")
    return out / "report.md"
