"""``ppobr export RUN_DIR DIR``: a trained single-agent run as a self-contained folder.

    DIR/model.safetensors        the network's weights
    DIR/config.json              the run's config
    DIR/obs_normalization.json   the observation normaliser's statistics (null: the run had none)
    DIR/ppobr_policy.json        the manifest: format, version, sha256 of the three files above
    DIR/metrics.json             the training curve's final return and an evaluation of the export
    DIR/learning_curve.png       return and epsilon against env steps (ppobr plot)
    DIR/replay.mp4               one deterministic episode, where the env renders and moviepy is there
    DIR/README.md                the model card: env, metrics, the curve, how to load it

``ppobr.load_policy(DIR)`` (or ``ppobr evaluate DIR``) loads it without the run directory
(:mod:`ppobr.policy_folder` reads and checks it). The layout is a Hugging Face model repository's
(the card's YAML header is the Hub's model-index), so ``huggingface_hub.upload_folder`` could
publish it; nothing here uploads. The evaluation in metrics.json is of the exported folder
itself, loaded back, so the card's number is what a user of the folder gets.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ppobr.policy_folder import CONFIG, MANIFEST, OBS_NORM, WEIGHTS, write_policy_folder

__all__ = ["export_run", "export_main"]

CURVE, VIDEO, CARD, METRICS = "learning_curve.png", "replay.mp4", "README.md", "metrics.json"


def _checkpoint(run_dir: Path) -> dict[str, Any]:
    from ppobr.checkpoint import load_checkpoint, upgrade_checkpoint
    from ppobr.runlog import POPULATION_FILE, RunDir

    if (run_dir / POPULATION_FILE).is_file() and not (run_dir / "config.json").exists():
        members = sorted(p.name for p in run_dir.glob("seed-*"))
        raise ValueError(f"{run_dir} is a population of {len(members)} runs; export one member, e.g. "
                         f"ppobr export {run_dir / (members[0] if members else 'seed-N')} DIR")
    run = RunDir(run_dir)
    kind = run.read_config().get("kind", "ppo")
    if kind != "ppo":
        raise ValueError(f"{run_dir} is a {kind} run; ppobr export supports single-agent (ppobr train) runs only")
    ckpt = upgrade_checkpoint(load_checkpoint(run.latest_checkpoint))
    if ckpt.get("kind") != "ppo":
        raise ValueError(f"{run.latest_checkpoint} is not a single-agent ppobr checkpoint")
    return ckpt


def _training(run_dir: Path) -> dict[str, Any]:
    from ppobr.runlog import read_metrics

    rows = read_metrics(run_dir / "metrics.jsonl") if (run_dir / "metrics.jsonl").is_file() else []
    last = [r["episode_return_last100"] for r in rows if r.get("episode_return_last100") is not None]
    return {"global_step": rows[-1]["global_step"] if rows else None,
            "final_return_last100": last[-1] if last else None, "iterations": len(rows)}


def _curve(run_dir: Path, out: Path) -> str | None:
    """The learning curve PNG, or why there is none."""
    try:
        from ppobr.plot import plot_runs

        plot_runs([str(run_dir)], str(out / CURVE), labels=[run_dir.name])
    except ImportError:
        return "no learning curve: matplotlib is not installed (pip install 'ppobr[bench]')"
    except ValueError as exc:
        return f"no learning curve: {exc}"
    return None


def _video(policy: Any, out: Path, seed: int) -> str | None:
    """One deterministic episode as replay.mp4, or why there is none (an env that cannot
    render rgb_array frames, or moviepy missing)."""
    from ppobr.ppo.evaluate import evaluate_policy

    with tempfile.TemporaryDirectory() as tmp:
        try:
            evaluate_policy(policy, 1, seed, True, video=str(Path(tmp) / "replay"))
        except Exception as exc:  # gymnasium's DependencyNotInstalled, an env without rgb_array, ...
            text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            return f"no replay video: {text}"
        clips = sorted((Path(tmp) / "replay").glob("*.mp4"))
        if not clips:
            return "no replay video: the env rendered no frames"
        shutil.move(str(clips[0]), out / VIDEO)
    return None


def _card(cfg: dict[str, Any], metrics: dict[str, Any], notes: list[str]) -> str:
    from ppobr import __version__

    env, ev, tr = cfg["env"], metrics["evaluation"], metrics["training"]
    name = f"ppobr-{cfg.get('schedule', 'ppobr')}-{env}".replace("/", "-").replace(":", "-")
    mean = f"{ev['mean_return']:.2f} +/- {ev['std_return']:.2f}"
    final = "n/a" if tr["final_return_last100"] is None else f"{tr['final_return_last100']:.2f}"
    lines = [
        "---", "library_name: ppobr", "tags:", "- reinforcement-learning", "- deep-reinforcement-learning",
        "- ppobr", f"- {env}", "model-index:", f"- name: {name}", "  results:", "  - task:",
        "      type: reinforcement-learning", "      name: reinforcement-learning", "    dataset:",
        f"      name: {env}", f"      type: {env}", "    metrics:", "    - type: mean_reward",
        f"      value: {mean}", "      name: mean_reward", "      verified: false", "---", "",
        f"# PPO with the `{cfg.get('schedule', 'ppobr')}` clip schedule on {env}", "",
        f"A PPO policy trained with ppobr {__version__} (clip schedule `{cfg.get('schedule')}`, objective "
        f"`{cfg.get('objective', 'clip')}`), exported with `ppobr export`.", "",
        "| | |", "|---|---|", f"| env | `{env}` |", f"| env steps | {tr['global_step']} |",
        f"| training return (mean of the last 100 episodes, at the end) | {final} |",
        f"| evaluation return ({ev['episodes']} episodes, deterministic, seeds {ev['seed']}-"
        f"{ev['seed'] + ev['episodes'] - 1}) | {mean} |", "",
    ]
    lines += [f"![learning curve]({CURVE})", ""] if (metrics.get("files") or {}).get(CURVE) else []
    lines += [f"Replay: [{VIDEO}]({VIDEO}) (one deterministic episode).", ""] if \
        (metrics.get("files") or {}).get(VIDEO) else []
    lines += [f"Note: {n}." for n in notes] + ([""] if notes else [])
    lines += [
        "## Load it", "", "```python", "import gymnasium as gym", "import ppobr", "",
        'policy = ppobr.load_policy("path/to/this/folder")  # pip install "ppobr[export]"',
        f'env = gym.make("{env}")', "obs, _ = env.reset(seed=0)", "action = policy.predict(obs)  # deterministic",
        "```", "", "or `ppobr evaluate path/to/this/folder --episodes 10`.", "",
        "## Files", "",
        f"- `{WEIGHTS}`: the network's weights; `{CONFIG}`: the run's config (env, network, settings);",
        f"  `{OBS_NORM}`: the observation normaliser (null: none); `{MANIFEST}`: the format and each file's sha256,",
        "  checked on load.",
        f"- `{METRICS}`: the numbers above. Publish the folder with `huggingface_hub.upload_folder` if you wish.", "",
    ]
    return "\n".join(lines)


def export_run(run_dir: str | Path, out: str | Path, episodes: int = 10, seed: int = 10_000,
               video: bool = True) -> Path:
    """Export ``run_dir`` to the folder ``out`` (new or empty); returns ``out``."""
    from ppobr.ppo.evaluate import evaluate_policy, load_policy

    run_dir, out = Path(run_dir), Path(out)
    if episodes < 1:
        raise ValueError(f"--episodes {episodes} must be 1 or more")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not an empty folder; export to a new one")
    ckpt = _checkpoint(run_dir)
    for path in write_policy_folder(out, ckpt["config"], ckpt["model"], ckpt["extra"].get("obs_norm")):
        path.chmod(0o644)  # safetensors writes its file owner-only; the folder is meant to be shared
    policy = load_policy(out)  # the folder, loaded back: what its users get
    returns = evaluate_policy(policy, episodes, seed, True)
    import numpy as np

    notes = [n for n in (_curve(run_dir, out), _video(policy, out, seed) if video else "no replay video: --no-video")
             if n]
    metrics = {"env": ckpt["config"]["env"], "schedule": ckpt["config"].get("schedule"),
               "training": _training(run_dir),
               "evaluation": {"episodes": episodes, "seed": seed, "deterministic": True,
                              "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
                              "returns": returns},
               "files": {name: (out / name).is_file() for name in (CURVE, VIDEO)}, "notes": notes}
    (out / METRICS).write_text(json.dumps(metrics, indent=2) + "\n")
    (out / CARD).write_text(_card(ckpt["config"], metrics, notes))
    return out


def export_main(argv: Sequence[str]) -> int:
    """``ppobr export RUN_DIR DIR``."""
    p = argparse.ArgumentParser(prog="ppobr export", description="Export a trained run as a self-contained "
                                "folder: safetensors weights, config, normaliser, model card, video (docs/export.md).")
    p.add_argument("run_dir")
    p.add_argument("out", metavar="DIR")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes for the model card")
    p.add_argument("--seed", type=int, default=10_000, help="the first evaluation episode's seed")
    p.add_argument("--video", action=argparse.BooleanOptionalAction, default=True,
                   help="record one replay episode (where the env renders)")
    args = p.parse_args(list(argv))
    out = export_run(args.run_dir, args.out, args.episodes, args.seed, args.video)
    metrics = json.loads((out / METRICS).read_text())
    ev = metrics["evaluation"]
    print(f"exported {args.run_dir} to {out}: evaluation return {ev['mean_return']:.2f} +/- "
          f"{ev['std_return']:.2f} over {ev['episodes']} episodes")
    for note in metrics["notes"]:
        print(f"note: {note}")
    return 0
