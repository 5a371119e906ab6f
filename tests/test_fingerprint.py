"""The single-agent trainer's metrics for fixed seeds: what holds on every CPU, and an opt-in
bit-for-bit guard for refactors.

Float rounding differs between CPUs in the last bits (the same "AMD EPYC" model name covers
chips that round differently), and PPO amplifies a last-bit difference until, tens of
iterations later, whole episodes differ. So the default suite checks only what is true
everywhere:

* determinism: the same seed twice in one process gives identical metrics;
* the first iterations match the committed record (``tests/data/ppo_fingerprint.json``) to a
  tolerance far above float rounding (the three CPUs recorded there differ by at most 7e-5
  relative in their first two iterations; the tolerance is 1e-3);
* learning is checked elsewhere (``tests/test_ppo_trainer.py``, the ``slow`` marker).

The bit-for-bit guard is opt-in, against a fingerprint recorded on the developer's own machine
before a refactor (a file that is never committed)::

    python tests/test_fingerprint.py --record      # before the refactor, on this machine
    python -m pytest -m fingerprint                # after each step: must pass bit for bit

If a change is *meant* to move the numbers, re-verify learning, then rewrite the committed
record of first iterations with ``python tests/test_fingerprint.py --reference`` and say so in
the commit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

if __name__ == "__main__":  # run as a script from anywhere: the repository root on the path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pytest

from benchmarks.runner import cpu_model

DATA = Path(__file__).parent / "data"
REFERENCE = DATA / "ppo_fingerprint.json"
"""Committed: the first iterations of each case, recorded on several CPUs."""
LOCAL = DATA / "fingerprint.local.json"
"""Not committed (.gitignore): this machine's full fingerprint, recorded before a refactor."""
TIME_KEYS = ("time_s", "steps_per_second", "schedule_time_s")
FIRST = 2
"""Iterations compared to the committed record: after two, a sample that lands on the clip
boundary on one CPU and not on another changes a clip fraction (pendulum, iteration 3: 1.3%)."""
REL, ABS = 1e-3, 1e-6

# every iteration of these ends at least one episode, so the rule for iterations that end none
# (which changed with the core) does not enter
CASES = {
    "cartpole-ppobr": dict(env="CartPole-v1", schedule="ppobr", total_timesteps=40 * 512),
    "cartpole-kl": dict(env="CartPole-v1", schedule="kl", total_timesteps=10 * 512),
    "cartpole-target-kl": dict(env="CartPole-v1", schedule="constant", target_kl=0.005,
                               total_timesteps=10 * 512),
    "pendulum-ppobr": dict(env="Pendulum-v1", schedule="ppobr", num_steps=1024, num_minibatches=16,
                           total_timesteps=25 * 1024),
    "lunarlander-ppobr": dict(env="LunarLander-v3", schedule="ppobr", num_envs=4, num_steps=256,
                              total_timesteps=6 * 1024),
}


def run_case(name: str, tmp: Path, max_iterations: int | None = None) -> list[dict]:
    """The case's metrics rows (wall-clock fields aside), through a JSON round trip as the
    records are; ``max_iterations`` stops early with the case's own budget (its learning-rate
    annealing) unchanged."""
    from ppobr.ppo import PPOConfig, PPOTrainer

    cfg = PPOConfig(seed=3, run_dir=str(tmp / name), progress=False, tensorboard=False, **CASES[name])
    trainer = PPOTrainer(cfg)
    try:
        rows = trainer.train(max_iterations=max_iterations)
    finally:
        trainer.close()
    return json.loads(json.dumps([{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]))


def diff(name: str, i: int, g: dict, w: dict) -> str:
    return f"{name}: iteration {i + 1} differs: " + ", ".join(
        f"{k}: {w.get(k)!r} -> {g.get(k)!r}" for k in sorted(set(g) | set(w)) if g.get(k) != w.get(k))


def close_to(got: dict, want: dict) -> bool:
    if got.keys() != want.keys():
        return False
    return all(got[k] == (pytest.approx(w, rel=REL, abs=ABS) if isinstance(w, float) else w)
               for k, w in want.items())


@pytest.mark.parametrize("name", list(CASES))
def test_first_iterations_match_the_record_to_tolerance(name, tmp_path):
    got = run_case(name, tmp_path, max_iterations=FIRST)
    prints = json.loads(REFERENCE.read_text())["fingerprints"]
    for i, g in enumerate(got):
        wants = [fp["cases"][name][i] for fp in prints]
        assert any(close_to(g, w) for w in wants), (
            diff(name, i, g, wants[0]) + f" (beyond rel {REL}; CPU {cpu_model()!r})")


@pytest.mark.parametrize("name", ["cartpole-ppobr", "pendulum-ppobr"])
def test_the_same_seed_twice_gives_identical_metrics(name, tmp_path):
    first = run_case(name, tmp_path / "a", max_iterations=4)
    second = run_case(name, tmp_path / "b", max_iterations=4)
    assert len(first) == 4
    for i, (a, b) in enumerate(zip(first, second)):
        assert a == b, diff(name, i, b, a)


def test_the_tolerance_would_catch_a_changed_algorithm(tmp_path):
    """The tolerance check is not vacuous: a different learning rate (a small, real change of
    the algorithm) falls outside it by the second iteration."""
    from ppobr.ppo import PPOConfig, PPOTrainer

    cfg = PPOConfig(seed=3, run_dir=None, progress=False, tensorboard=False, vf_coef=0.45,
                    **CASES["cartpole-kl"])
    trainer = PPOTrainer(cfg)
    try:
        rows = json.loads(json.dumps(trainer.train(max_iterations=FIRST)))
    finally:
        trainer.close()
    want = json.loads(REFERENCE.read_text())["fingerprints"][0]["cases"]["cartpole-kl"]
    assert not close_to({k: v for k, v in rows[1].items() if k not in TIME_KEYS}, want[1])


@pytest.mark.fingerprint
@pytest.mark.parametrize("name", list(CASES))
def test_metrics_match_this_machines_fingerprint_bit_for_bit(name, tmp_path):
    if not LOCAL.exists():
        pytest.skip(f"no local fingerprint ({LOCAL.name}): record one before the refactor with "
                    "`python tests/test_fingerprint.py --record`")
    mine = json.loads(LOCAL.read_text())
    if mine["cpu_model"] != cpu_model():
        pytest.skip(f"{LOCAL.name} was recorded on {mine['cpu_model']!r}, this CPU is {cpu_model()!r}: "
                    "record it again here")
    want = mine["cases"][name]
    got = run_case(name, tmp_path)
    assert len(got) == len(want), f"{name}: {len(got)} iterations, the fingerprint has {len(want)}"
    bad = next((i for i, (g, w) in enumerate(zip(got, want)) if g != w), None)
    assert bad is None, diff(name, bad, got[bad], want[bad])


def main(argv: list[str]) -> None:
    import tempfile

    if not argv or argv[0] not in ("--record", "--reference"):
        sys.exit("usage: python tests/test_fingerprint.py --record | --reference\n"
                 "  --record     this machine's full fingerprint for `pytest -m fingerprint` (not committed)\n"
                 "  --reference  the committed first iterations (only when a change is meant to move them)")
    with tempfile.TemporaryDirectory() as d:
        if argv[0] == "--record":
            mine = {"cpu_model": cpu_model(), "cases": {n: run_case(n, Path(d)) for n in CASES}}
            LOCAL.write_text(json.dumps(mine) + "\n")
            print(f"wrote {LOCAL} ({mine['cpu_model']}): now `python -m pytest -m fingerprint`", file=sys.stderr)
        else:
            first = {"cpu_model": cpu_model(), "cases": {n: run_case(n, Path(d), FIRST) for n in CASES}}
            REFERENCE.write_text(json.dumps({"fingerprints": [first]}) + "\n")
            print(f"wrote {REFERENCE}: the first {FIRST} iterations of each case", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1:])
