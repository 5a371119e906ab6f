"""The single-agent trainer's metrics for fixed seeds, against a fingerprint (taken when single
runs became populations of one with their own permutation generator, issue 13).

If a change is *meant* to move these numbers, re-verify learning, regenerate the file with
``python tests/test_fingerprint.py`` and say so in the commit; otherwise this test failing means
the refactor changed the algorithm.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

FINGERPRINT = Path(__file__).parent / "data" / "ppo_fingerprint.json"
TIME_KEYS = ("time_s", "steps_per_second", "schedule_time_s")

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


def run_case(name: str, tmp: Path) -> list[dict]:
    from ppobr.ppo import PPOConfig, PPOTrainer

    cfg = PPOConfig(seed=3, run_dir=str(tmp / name), progress=False, tensorboard=False, **CASES[name])
    trainer = PPOTrainer(cfg)
    try:
        rows = trainer.train()
    finally:
        trainer.close()
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


@pytest.mark.parametrize("name", list(CASES))
def test_metrics_match_the_fingerprint(name, tmp_path):
    want = json.loads(FINGERPRINT.read_text())[name]
    got = json.loads(json.dumps(run_case(name, tmp_path)))  # the same float -> JSON round trip
    assert len(got) == len(want)
    for i, (g, w) in enumerate(zip(got, want)):
        assert g == w, f"{name}: iteration {i + 1} differs: " + ", ".join(
            f"{k}: {w.get(k)!r} -> {g.get(k)!r}" for k in sorted(set(g) | set(w)) if g.get(k) != w.get(k))


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        data = {name: run_case(name, Path(d)) for name in CASES}
    FINGERPRINT.write_text(json.dumps(data) + "\n")
    print(f"wrote {FINGERPRINT} ({', '.join(f'{k}: {len(v)} rows' for k, v in data.items())})", file=sys.stderr)
