"""``--device``: auto's rule, the one-line refusal of a device this machine lacks, the resolved
device in config.json, and checkpoints that hold CPU tensors so that a run resumes anywhere.
On a CPU-only machine the device path runs with device "cpu"; ``python -m benchmarks.device_check``
is the check for a machine with an accelerator."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from ppobr.checkpoint import load_checkpoint, save_checkpoint
from ppobr.devices import available_devices, resolve_device
from ppobr.marl import MARLConfig, MARLTrainer
from ppobr.ppo import PPOConfig, PPOTrainer, load_policy

QUIET = dict(progress=False, tensorboard=False)
NO_CUDA = not torch.cuda.is_available()


def test_auto_takes_an_accelerator_only_where_it_pays():
    have = available_devices()
    assert have[0] == "cpu"
    assert resolve_device("auto", wants_accelerator=False) == "cpu"
    accel = next((d for d in ("cuda", "mps") if d in have), "cpu")
    assert resolve_device("auto", wants_accelerator=True) == accel
    assert resolve_device(" CPU ", wants_accelerator=True) == "cpu"


@pytest.mark.parametrize("bad, needle", [("gpu", "invalid"), ("cuda:x", "invalid")])
def test_a_malformed_device_is_refused(bad, needle):
    with pytest.raises(ValueError, match=needle):
        resolve_device(bad, wants_accelerator=False)
    with pytest.raises(ValueError, match="device"):
        PPOConfig(device=bad)


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
def test_a_device_this_machine_lacks_is_refused_in_one_line(tmp_path):
    with pytest.raises(ValueError, match="not available here.*available: cpu"):
        resolve_device("cuda", wants_accelerator=False)
    for cmd in (["train", "--device", "cuda:0"], ["train-marl", "--env", "mpe2.simple_spread", "--device", "cuda"]):
        res = subprocess.run([sys.executable, "-m", "ppobr.cli", *cmd], capture_output=True, text=True,
                             cwd=tmp_path, env={**os.environ, "PPOBR_DEBUG": ""})
        assert res.returncode == 2, res.stderr
        lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
        assert len(lines) == 1 and "not available here" in lines[0] and "available: cpu" in lines[0]
        assert not (tmp_path / "runs").exists()


def test_config_json_records_the_resolved_device(tmp_path):
    tr = PPOTrainer(PPOConfig(env="CartPole-v1", total_timesteps=256, num_envs=2, num_steps=64,
                              run_dir=str(tmp_path / "p"), **QUIET))
    tr.train()
    tr.close()
    assert json.loads((tmp_path / "p" / "config.json").read_text())["device"] == "cpu"
    m = MARLTrainer(MARLConfig(env="mpe2.simple_spread", total_timesteps=64, num_envs=2, num_steps=32,
                               num_minibatches=2, update_epochs=1, run_dir=str(tmp_path / "m"), **QUIET))
    m.train()
    m.close()
    assert json.loads((tmp_path / "m" / "config.json").read_text())["device"] == "cpu"


def test_checkpoints_hold_cpu_tensors_and_a_run_resumes_and_evaluates_on_another_device_setting(tmp_path):
    run = tmp_path / "r"
    cfg = PPOConfig(env="CartPole-v1", total_timesteps=3 * 256, num_envs=2, num_steps=128, device="cpu",
                    checkpoint_every=1, run_dir=str(run), **QUIET)
    first = PPOTrainer(cfg)
    first.train(max_iterations=2)
    first.close()

    def devices(x):
        if isinstance(x, torch.Tensor):
            yield x.device.type
        elif isinstance(x, dict):
            for v in x.values():
                yield from devices(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                yield from devices(v)

    assert set(devices(load_checkpoint(run / "checkpoints" / "latest.pt"))) == {"cpu"}
    resumed = PPOTrainer(PPOConfig(**{**cfg.__dict__, "device": "auto", "resume": True}))
    assert resumed.iteration == 2
    resumed.train()
    resumed.close()
    policy = load_policy(run, device="cpu")
    assert policy.predict(torch.zeros(4).numpy()) in (0, 1)


def test_save_checkpoint_moves_every_tensor_to_the_cpu(tmp_path, monkeypatch):
    """A tensor on another device is saved as a CPU tensor (``.cpu()`` is what the saver calls:
    a stand-in tensor records it, since this machine has no second device)."""
    calls = []

    class OnDevice(torch.Tensor):
        @property
        def device(self):
            return torch.device("meta")

        def cpu(self, *a, **k):
            calls.append(1)
            return torch.Tensor(self.as_subclass(torch.Tensor))

    t = torch.ones(3).as_subclass(OnDevice)
    save_checkpoint(tmp_path / "c.pt", {"model": {"w": t}, "list": [t]})
    assert len(calls) == 2
    back = load_checkpoint(tmp_path / "c.pt")
    assert torch.equal(back["model"]["w"], torch.ones(3)) and type(back["model"]["w"]) is torch.Tensor


def test_the_device_checks_agreement_measure_finds_identical_runs_identical():
    from benchmarks.device_check import agreement

    out = agreement("cpu", 1)
    assert set(out) == {"CartPole-v1", "Hopper-v5"}
    assert all(v["identical"] and v["agree"] and v["max_relative_difference"] == 0.0 for v in out.values())


@pytest.mark.parametrize("fast_update", [True, False], ids=["fast-gradient", "autograd"])
def test_compile_gives_the_eager_update_up_to_float_rounding_and_a_resume_may_drop_it(tmp_path, fast_update):
    import torch._dynamo
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    rows = {}
    for mode in (False, True):
        cfg = PPOConfig(env="CartPole-v1", total_timesteps=1024, seed=5, compile=mode, fast_update=fast_update,
                        run_dir=str(tmp_path / f"c{int(mode)}"), checkpoint_every=1, **QUIET)
        tr = PPOTrainer(cfg)
        assert tr.learner.compile is mode
        rows[mode] = tr.train(max_iterations=1)[0]
        tr.close()
        assert (counters["frames"]["ok"] > 0) is mode  # the update went through the compiler only with --compile
    for k in ("policy_loss", "value_loss", "approx_kl", "entropy_loss", "clip_fraction"):
        assert rows[True][k] == pytest.approx(rows[False][k], rel=1e-4, abs=1e-7), k
    assert json.loads((tmp_path / "c1" / "config.json").read_text())["compile"] is True
    # --compile is how a run is computed, not what it is: a resume may switch it
    tr = PPOTrainer(PPOConfig(env="CartPole-v1", total_timesteps=1024, seed=5, compile=False, fast_update=fast_update,
                              run_dir=str(tmp_path / "c1"), checkpoint_every=1, resume=True, **QUIET))
    assert tr.iteration == 1 and tr.learner.compile is False
    tr.close()


def test_rng_state_carries_cuda_states_only_where_cuda_ran(monkeypatch):
    from ppobr import checkpoint

    assert "cuda" not in checkpoint.rng_state() or torch.cuda.is_initialized()
    # a CUDA checkpoint resumed on a machine without CUDA: its CUDA states are skipped, the rest restored
    state = checkpoint.rng_state()
    state["cuda"] = [torch.zeros(16, dtype=torch.uint8)]
    before = torch.rand(3)
    checkpoint.set_rng_state(state)
    if NO_CUDA:
        assert torch.equal(torch.rand(3), before)
    # and where CUDA is initialised, its states go into the checkpoint and come back
    saved = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: [torch.arange(4, dtype=torch.uint8)])
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", lambda states: saved.extend(states))
    st = checkpoint.rng_state()
    assert torch.equal(st["cuda"][0], torch.arange(4, dtype=torch.uint8))
    checkpoint.set_rng_state(st)
    assert len(saved) == 1 and torch.equal(saved[0], torch.arange(4, dtype=torch.uint8))


def test_compile_in_train_marl_gives_the_eager_update_up_to_float_rounding(tmp_path):
    import torch._dynamo
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    rows = {}
    for mode in (False, True):
        cfg = MARLConfig(env="mpe2.simple_spread", total_timesteps=256, num_envs=2, num_steps=64, seed=2,
                         compile=mode, run_dir=str(tmp_path / f"m{int(mode)}"), **QUIET)
        tr = MARLTrainer(cfg)
        rows[mode] = tr.train(max_iterations=1)[0]
        tr.close()
        assert (counters["frames"]["ok"] > 0) is mode
    for k in ("policy_loss", "value_loss", "approx_kl", "entropy_loss"):
        assert rows[True][k] == pytest.approx(rows[False][k], rel=1e-4, abs=1e-7), k


def test_the_device_checks_verl_step_says_why_it_is_skipped_without_verl():
    pytest.importorskip("benchmarks.device_check")
    try:
        import verl  # noqa: F401
        pytest.skip("verl is installed: tests/test_verl_example.py measures the step")
    except ImportError:
        pass
    from benchmarks.device_check import main, verl_step

    assert "bash .ci/verl" in verl_step("cpu", quick=True)["skipped"]
    assert main(["--device", "cpu", "--quick", "--only", "verl"]) == 0
