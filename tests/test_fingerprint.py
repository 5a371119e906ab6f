"""The single-agent trainer's metrics for fixed seeds, against a fingerprint (taken when single
runs became populations of one with their own permutation generator, issue 13).

Float rounding differs between CPUs (an AVX2-only AMD EPYC and an Intel Xeon give different
last bits from the first update on), so the file holds one fingerprint per CPU: its model name
and its widest vector ISA (``isa``: an AVX-512 EPYC, which reports the same model name, rounds
unlike the AVX2-only one), each taken from the same code. A fingerprint without ``isa`` was
recorded before the ISA was, and stands for its model name on any ISA that has no fingerprint
of its own. On a recorded CPU the run must match its fingerprint bit for bit; on a CPU with no
fingerprint, the first iteration must match a recorded one to float rounding.

If a change is *meant* to move these numbers, re-verify learning, regenerate the file with
``PYTHONPATH=. python tests/test_fingerprint.py`` (this machine's fingerprint only) and say so in
the commit; ``PYTHONPATH=. python tests/test_fingerprint.py --add`` adds this machine's fingerprint to the others, for
code that has not changed. Otherwise this test failing means the refactor changed the algorithm.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from benchmarks.runner import cpu_model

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


def cpu_isa() -> str:
    """The widest vector instruction set /proc/cpuinfo reports: avx512, avx2, or other."""
    try:
        with open("/proc/cpuinfo") as fh:
            flags = next((ln.split(":", 1)[1].split() for ln in fh if ln.startswith("flags")), [])
    except OSError:
        flags = []
    return "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "other"


def this_cpu(prints: list[dict]) -> list[dict]:
    """The fingerprints recorded on this CPU: its model and ISA, else its model with no ISA."""
    model = [fp for fp in prints if fp["cpu_model"] == cpu_model()]
    exact = [fp for fp in model if fp.get("isa") == cpu_isa()]
    return exact or [fp for fp in model if "isa" not in fp and not any(o.get("isa") == cpu_isa() for o in model)]


def run_case(name: str, tmp: Path) -> list[dict]:
    from ppobr.ppo import PPOConfig, PPOTrainer

    cfg = PPOConfig(seed=3, run_dir=str(tmp / name), progress=False, tensorboard=False, **CASES[name])
    trainer = PPOTrainer(cfg)
    try:
        rows = trainer.train()
    finally:
        trainer.close()
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


def diff(name: str, i: int, g: dict, w: dict) -> str:
    return f"{name}: iteration {i + 1} differs: " + ", ".join(
        f"{k}: {w.get(k)!r} -> {g.get(k)!r}" for k in sorted(set(g) | set(w)) if g.get(k) != w.get(k))


@pytest.mark.parametrize("name", list(CASES))
def test_metrics_match_the_fingerprint(name, tmp_path):
    prints = json.loads(FINGERPRINT.read_text())["fingerprints"]
    got = json.loads(json.dumps(run_case(name, tmp_path)))  # the same float -> JSON round trip
    if any(fp["cases"][name] == got for fp in prints):
        return
    mine = this_cpu(prints)
    if mine:  # this CPU has a fingerprint: bit for bit
        want = mine[0]["cases"][name]
        assert len(got) == len(want), f"{name}: {len(got)} iterations, the fingerprint has {len(want)}"
        bad = next(i for i, (g, w) in enumerate(zip(got, want)) if g != w)
        pytest.fail(diff(name, bad, got[bad], want[bad]))
    # a CPU with no fingerprint: its rounding differs, so only the first iteration is comparable
    assert len(got) == len(prints[0]["cases"][name])
    g, w = got[0], prints[0]["cases"][name][0]
    assert g.keys() == w.keys(), diff(name, 0, g, w)
    for k in g:
        want = pytest.approx(w[k], rel=1e-4, abs=1e-6) if isinstance(w[k], float) else w[k]
        assert g[k] == want, diff(name, 0, g, w) + f" (CPU {cpu_model()!r}, {cpu_isa()}, has no fingerprint)"


def test_a_fingerprint_is_this_cpus_by_model_and_isa(monkeypatch):
    mod = sys.modules[__name__]
    prints = [{"cpu_model": "X", "cases": {}}, {"cpu_model": "E", "isa": "avx2", "cases": {}},
              {"cpu_model": "E", "isa": "avx512", "cases": {}}, {"cpu_model": "F", "cases": {}}]
    for model, isa, want in (("E", "avx512", [2]), ("E", "avx2", [1]), ("E", "other", []),
                             ("X", "avx512", [0]), ("F", "avx2", [3]), ("G", "avx2", [])):
        monkeypatch.setattr(mod, "cpu_model", lambda m=model: m)
        monkeypatch.setattr(mod, "cpu_isa", lambda i=isa: i)
        assert [prints.index(fp) for fp in this_cpu(prints)] == want, (model, isa)


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        mine = {"cpu_model": cpu_model(), "isa": cpu_isa(),
                "cases": {name: run_case(name, Path(d)) for name in CASES}}
    prints = []
    if "--add" in sys.argv[1:]:
        prints = [fp for fp in json.loads(FINGERPRINT.read_text())["fingerprints"]
                  if (fp["cpu_model"], fp.get("isa")) != (mine["cpu_model"], mine["isa"])]
    FINGERPRINT.write_text(json.dumps({"fingerprints": prints + [mine]}) + "\n")
    print(f"wrote {FINGERPRINT}: {len(prints) + 1} fingerprints, this machine's ({mine['cpu_model']}): "
          + ", ".join(f"{k}: {len(v)} rows" for k, v in mine["cases"].items()), file=sys.stderr)
