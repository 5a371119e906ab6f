"""GRPOBRTrainer against TRL's own GRPOTrainer, with tiny models (a few seconds each)."""

from __future__ import annotations

import copy
import json
import random
import sys
import warnings

import numpy as np
import pytest
import torch
from conftest import ScalarOnlySchedule

pytest.importorskip("trl")

from trl import GRPOConfig, GRPOTrainer  # noqa: E402

from ppobr.schedules import PPOBRSchedule  # noqa: E402
from ppobr_trl import GRPOBRTrainer, grpo_reward  # noqa: E402
from ppobr_trl._common import SCHEDULE_FILE  # noqa: E402
from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2, warm_up  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def parts():
    tok = char_tokenizer()
    base = tiny_gpt2(tok, seed=0)
    warm_up(base, tok, steps=60)
    ds = prompt_dataset(tok, 32).remove_columns(["input_ids"])
    return tok, base, ds


def make(cls, parts, out, *, num_iterations=2, max_steps=6, save_steps=None, epsilon_high=None,
         disable_dropout=False, **kw):
    tok, base, ds = parts
    np.random.seed(0)
    random.seed(0)
    torch.manual_seed(0)
    cfg = GRPOConfig(
        output_dir=str(out), per_device_train_batch_size=8, num_generations=4,
        max_completion_length=4, num_iterations=num_iterations, max_steps=max_steps,
        report_to="none", logging_steps=1, bf16=False, disable_tqdm=True, learning_rate=3e-3,
        seed=0, beta=0.0, epsilon_high=epsilon_high, disable_dropout=disable_dropout,
        save_strategy="no" if save_steps is None else "steps", save_steps=save_steps or 500)
    return cls(model=copy.deepcopy(base), reward_funcs=[grpo_reward(addition_reward)], args=cfg,
               train_dataset=ds, processing_class=tok, **kw)


class ClampSpy:
    """Records the (low, high) bounds of GRPO's ratio clamp inside its loss."""

    def __init__(self, monkeypatch):
        self.bounds = []
        real = torch.clamp

        def spy(*args, **kw):
            caller = sys._getframe(1).f_code
            if caller.co_name == "_compute_loss" and caller.co_filename.endswith("grpo_trainer.py") and len(args) == 3:
                lo, hi = args[1], args[2]
                self.bounds.append((lo.clone() if isinstance(lo, torch.Tensor) else lo,
                                    hi.clone() if isinstance(hi, torch.Tensor) else hi))
            return real(*args, **kw)

        monkeypatch.setattr(torch, "clamp", spy)


class TracedSchedule(PPOBRSchedule):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.outputs, self.iterations, self.token_outputs = [], [], []

    def update(self, signals):
        self.iterations.append(signals.iteration)
        self.outputs.append(super().update(signals))
        return self.outputs[-1]

    def elementwise(self, entropy, max_entropy=None, action_dims=1):
        eps = super().elementwise(entropy, max_entropy=max_entropy, action_dims=action_dims)
        self.token_outputs.append(eps.clone())
        return eps


def params(t):
    return [p.detach().clone() for p in t.model.parameters()]


def test_constant_threshold_reproduces_trl_grpo_exactly(parts, tmp_path):
    parent = make(GRPOTrainer, parts, tmp_path / "p")
    parent.train()
    ours = make(GRPOBRTrainer, parts, tmp_path / "o", epsilon=0.2)
    ours.train()
    token = make(GRPOBRTrainer, parts, tmp_path / "t", token_level=True,
                 epsilon=PPOBRSchedule(lambda1=0.0, lambda2=0.0))
    token.train()
    for other in (ours, token):
        assert max(float((a - b).abs().max()) for a, b in zip(params(parent), params(other))) == 0.0
    moved = max(float((a - b).abs().max()) for a, b in zip(params(ours), parts[1].parameters()))
    assert moved > 1e-4


@pytest.mark.parametrize("num_iterations", [2, 1])
def test_clip_used_by_the_loss_is_the_schedules_output(parts, tmp_path, monkeypatch, num_iterations):
    spy = ClampSpy(monkeypatch)
    sched = TracedSchedule(window=1, temperature=0.5)
    t = make(GRPOBRTrainer, parts, tmp_path / "r", num_iterations=num_iterations, epsilon=sched)
    t.train()
    n_gen = 6 // num_iterations
    assert len(sched.outputs) == n_gen and len(spy.bounds) == 6
    for step, (lo, hi) in enumerate(spy.bounds):
        eps = sched.outputs[step // num_iterations]
        assert (lo, hi) == (1 - eps, 1 + eps), f"step {step}: clamp {lo, hi}, schedule {eps}"
    assert len(set(sched.outputs)) > 1
    logged = [h["epsilon"] for h in t.state.log_history if "epsilon" in h]
    assert logged == pytest.approx([sched.outputs[s // num_iterations] for s in range(6)])


def test_asymmetric_clip_keeps_the_configured_ratio(parts, tmp_path, monkeypatch):
    spy = ClampSpy(monkeypatch)
    sched = TracedSchedule(window=1)
    t = make(GRPOBRTrainer, parts, tmp_path / "r", epsilon=sched, epsilon_high=0.28)
    t.train()
    for step, (lo, hi) in enumerate(spy.bounds):
        eps = sched.outputs[step // 2]
        assert lo == pytest.approx(1 - eps) and hi == pytest.approx(1 + 1.4 * eps)
    # the logs carry the upper threshold too, as they do for a symmetric clip's one
    logged = [(h["epsilon"], h["epsilon_high"]) for h in t.state.log_history if "epsilon" in h]
    assert len(logged) == 6 and all(hi == pytest.approx(1.4 * lo) for lo, hi in logged)


def test_a_symmetric_clip_logs_no_upper_threshold(parts, tmp_path):
    t = make(GRPOBRTrainer, parts, tmp_path / "r", epsilon=TracedSchedule(window=1))
    t.train()
    assert [h for h in t.state.log_history if "epsilon" in h]
    assert not [h for h in t.state.log_history if "epsilon_high" in h]


def test_token_mode_clamps_each_token_with_its_own_threshold(parts, tmp_path, monkeypatch):
    spy = ClampSpy(monkeypatch)
    sched = TracedSchedule(window=1)
    t = make(GRPOBRTrainer, parts, tmp_path / "r", epsilon=sched, token_level=True)
    t.train()
    assert len(spy.bounds) == 6 and len(sched.token_outputs) == 6
    for (lo, hi), eps in zip(spy.bounds, sched.token_outputs):
        assert isinstance(lo, torch.Tensor) and lo.shape == eps.shape
        assert torch.equal(lo, 1 - eps) and torch.equal(hi, 1 + eps)
        assert float(eps.min()) >= sched.eps_min - 1e-6 and float(eps.max()) <= sched.eps_max + 1e-6
    # Off-policy: both passes over one generation batch use the generating policy's thresholds.
    assert torch.equal(sched.token_outputs[0], sched.token_outputs[1])
    assert any(float(e.max() - e.min()) > 1e-4 for e in sched.token_outputs)
    assert isinstance(t.epsilon_low, float)  # scalars again outside the loss
    assert all({"epsilon_mean", "epsilon_min", "epsilon_max"} <= h.keys() for h in t.state.log_history[:-1])
    assert not [h for h in t.state.log_history if "epsilon_high_mean" in h]  # symmetric: no upper


def test_token_mode_with_clip_higher_logs_the_upper_thresholds(parts, tmp_path, monkeypatch):
    spy = ClampSpy(monkeypatch)
    t = make(GRPOBRTrainer, parts, tmp_path / "r", epsilon=TracedSchedule(window=1), token_level=True,
             epsilon_high=0.28)
    t.train()
    assert len(spy.bounds) == 6 and all(torch.allclose(hi - 1, 1.4 * (1 - lo)) for lo, hi in spy.bounds)
    logged = [h for h in t.state.log_history if "epsilon_mean" in h]
    assert logged and all(h["epsilon_high_mean"] == pytest.approx(1.4 * h["epsilon_mean"], rel=1e-5) for h in logged)


def test_on_policy_token_mode_updates_once_per_generation(parts, tmp_path, monkeypatch):
    # num_iterations=1: no old-log-prob pass, so the update and the per-token thresholds come
    # from the first loss forward after generation (the unchanged generating policy).
    spy = ClampSpy(monkeypatch)
    sched = TracedSchedule(window=1)
    make(GRPOBRTrainer, parts, tmp_path / "r", num_iterations=1, epsilon=sched, token_level=True).train()
    assert len(sched.outputs) == 6 and len(spy.bounds) == 6 and len(sched.token_outputs) == 6
    for (lo, _), eps in zip(spy.bounds, sched.token_outputs):
        assert torch.equal(lo, 1 - eps)


def test_checkpoint_resume_restores_the_schedule(parts, tmp_path):
    a = make(GRPOBRTrainer, parts, tmp_path / "a", save_steps=2, epsilon=PPOBRSchedule(window=1))
    a.train()
    saved = json.loads((tmp_path / "a" / "checkpoint-4" / SCHEDULE_FILE).read_text())
    assert saved["iteration"] == 2
    sched = TracedSchedule(window=1)
    b = make(GRPOBRTrainer, parts, tmp_path / "b", epsilon=sched)
    b.train(resume_from_checkpoint=str(tmp_path / "a" / "checkpoint-4"))
    assert sched.iterations == [2]  # one more generation after step 4, numbered on from the save
    rw, saved_rw = sched.state_dict()["rewards"], saved["schedule"]["rewards"]
    assert rw["history"][:1] == saved_rw["history"][-1:]


def test_bad_configuration_is_refused(parts, tmp_path):
    with pytest.raises(TypeError, match="EpsilonSchedule"):
        make(GRPOBRTrainer, parts, tmp_path / "x", epsilon=[0.2])
    with pytest.raises(TypeError, match="ElementwiseSchedule"):
        make(GRPOBRTrainer, parts, tmp_path / "x", epsilon=ScalarOnlySchedule(), token_level=True)
    tok, base, ds = parts
    for loss, needle in (("sapo", "soft gate"), ("cispo", "not a trust region"), ("vespo", "without a clip")):
        cfg = GRPOConfig(output_dir=str(tmp_path / "x"), loss_type=loss, report_to="none", bf16=False,
                         per_device_train_batch_size=8, num_generations=4, num_iterations=2)
        with pytest.raises(ValueError, match=needle):
            GRPOBRTrainer(model=copy.deepcopy(base), reward_funcs=[grpo_reward(addition_reward)],
                          args=cfg, train_dataset=ds, processing_class=tok)


@pytest.mark.parametrize("loss_type, level, epsilon_high", [
    ("grpo", "token", None), ("bnpo", "token", None), ("dr_grpo", "token", None),
    ("dapo", "token", 0.28),  # DAPO's clip-higher: PPO-BR scales both bounds, keeping 0.28 / 0.2
    ("grpo", "sequence", 4e-4 / 3e-4 * 0.2),  # GSPO's sequence-level ratio and its 4 : 3 asymmetry
])
def test_threshold_drives_the_clip_under_every_clipped_loss_type(parts, tmp_path, monkeypatch, loss_type,
                                                                 level, epsilon_high):
    spy = ClampSpy(monkeypatch)
    sched = TracedSchedule(window=1)
    tok, base, ds = parts
    cfg = GRPOConfig(output_dir=str(tmp_path), per_device_train_batch_size=8, num_generations=4,
                     max_completion_length=4, num_iterations=2, max_steps=4, report_to="none",
                     logging_steps=1, bf16=False, disable_tqdm=True, learning_rate=3e-3, seed=0,
                     beta=0.0, epsilon_high=epsilon_high, save_strategy="no", loss_type=loss_type,
                     importance_sampling_level=level)
    t = GRPOBRTrainer(model=copy.deepcopy(base), reward_funcs=[grpo_reward(addition_reward)], args=cfg,
                      train_dataset=ds, processing_class=tok, epsilon=sched)
    t.train()
    ratio = 1.0 if epsilon_high is None else epsilon_high / 0.2
    assert len(spy.bounds) == 4 and len(sched.outputs) == 2
    for step, (lo, hi) in enumerate(spy.bounds):
        eps = sched.outputs[step // 2]
        assert lo == pytest.approx(1 - eps) and hi == pytest.approx(1 + ratio * eps)


@pytest.fixture(scope="module")
def saved_base(parts, tmp_path_factory):
    # beta > 0 makes TRL load a reference model from the policy's name: a local folder here
    folder = tmp_path_factory.mktemp("base")
    parts[1].save_pretrained(folder)
    return str(folder)


class EntropySchedule(PPOBRSchedule):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.entropies = []

    def update(self, signals):
        self.entropies.append(signals.entropy)
        return super().update(signals)


@pytest.mark.parametrize("num_iterations", [1, 2])
def test_schedule_entropy_is_trls_logged_policy_entropy_with_beta(parts, saved_base, tmp_path, monkeypatch,
                                                                  num_iterations):
    # The audit's case: with beta > 0 TRL also runs the reference model during generation, and
    # on-policy (one iteration) that is the only forward there; its entropy must not be taken.
    tok, _, ds = parts
    cfg = GRPOConfig(output_dir=str(tmp_path), per_device_train_batch_size=8, num_generations=4,
                     max_completion_length=4, num_iterations=num_iterations, max_steps=6, report_to="none",
                     logging_steps=1, bf16=False, disable_tqdm=True, learning_rate=3e-3, seed=0, beta=0.04,
                     disable_dropout=True, save_strategy="no")
    sched = EntropySchedule(window=1)
    entropy_asked = []
    real = GRPOTrainer._get_per_token_logps_and_entropies

    def spy(self, model, *args, compute_entropy=False, **kw):
        entropy_asked.append((model is self.ref_model, compute_entropy))
        return real(self, model, *args, compute_entropy=compute_entropy, **kw)

    monkeypatch.setattr(GRPOTrainer, "_get_per_token_logps_and_entropies", spy)
    with pytest.warns(UserWarning) if num_iterations == 1 else _no_warning():
        t = GRPOBRTrainer(model=saved_base, reward_funcs=[grpo_reward(addition_reward)], args=cfg,
                          train_dataset=ds, processing_class=tok, epsilon=sched)
    assert t.ref_model is not None
    t.train()
    logged = [h["entropy"] for h in t.state.log_history if "entropy" in h]
    assert len(logged) == 6 and len(sched.entropies) == 6 // num_iterations
    # one update per generation batch, from the policy that generated it: TRL's logged entropy
    # at the first step on that batch (the policy has not changed yet; no dropout)
    assert sched.entropies == pytest.approx(logged[::num_iterations], rel=1e-5)
    assert len(set(round(e, 4) for e in sched.entropies)) > 1
    assert (True, True) not in entropy_asked  # the reference pass computes no entropy


class _no_warning:
    def __enter__(self):
        self._cm = warnings.catch_warnings(record=True)
        self.records = self._cm.__enter__()
        warnings.simplefilter("always")

    def __exit__(self, *exc):
        self._cm.__exit__(*exc)
        assert not [w for w in self.records if "never acts" in str(w.message)]


def test_on_policy_single_iteration_warns_in_one_line(parts, tmp_path):
    with pytest.warns(UserWarning, match="never acts") as rec:
        make(GRPOBRTrainer, parts, tmp_path / "a", num_iterations=1, epsilon=PPOBRSchedule())
    msg = [str(w.message) for w in rec if "never acts" in str(w.message)]
    assert len(msg) == 1 and "\n" not in msg[0] and "num_iterations >= 2" in msg[0]
    with _no_warning():
        make(GRPOBRTrainer, parts, tmp_path / "b", num_iterations=2, epsilon=PPOBRSchedule())


def test_a_schedule_far_from_the_configs_scale_warns(parts, tmp_path):
    tok, base, ds = parts
    cfg = GRPOConfig(output_dir=str(tmp_path), report_to="none", bf16=False, per_device_train_batch_size=8,
                     num_generations=4, num_iterations=2, importance_sampling_level="sequence", loss_type="grpo",
                     epsilon=3e-4, epsilon_high=4e-4)
    with pytest.warns(UserWarning, match=r"PPOBRSchedule\(eps0=0.0003\)"):
        GRPOBRTrainer(model=copy.deepcopy(base), reward_funcs=[grpo_reward(addition_reward)], args=cfg,
                      train_dataset=ds, processing_class=tok, epsilon=PPOBRSchedule())


def test_clip_fraction_is_logged_apart_for_on_and_off_policy_steps(parts, tmp_path):
    """Each optimizer step's clip fraction is filed by whether the clip could act: the batch's
    first step runs on the generating policy (ratio 1 without dropout: exactly 0), the second on
    the updated one. TRL's own log row of a batch holds only the first (issue 28)."""
    from benchmarks.lm_task import optimizer_steps

    t = make(GRPOBRTrainer, parts, tmp_path, num_iterations=2, max_steps=6, disable_dropout=True,
             epsilon=PPOBRSchedule())
    t.train()
    logs = [h for h in t.state.log_history if "clip_ratio/region_mean" in h]
    assert len(logs) == 6
    for i, h in enumerate(logs):
        on_policy = i % 2 == 0
        assert ("clip_fraction/on_policy" in h) == on_policy
        assert ("clip_fraction/off_policy" in h) == (not on_policy)
        assert ("reward" in h) == on_policy  # generation metrics come with the batch's first step
        assert h[f"clip_fraction/{'on' if on_policy else 'off'}_policy"] == h["clip_ratio/region_mean"]
        if on_policy:
            assert h["clip_fraction/on_policy"] == 0.0
    steps = optimizer_steps(t.state.log_history)
    assert [(s["iteration"], s["step_in_batch"], s["on_policy"]) for s in steps] == [
        (1, 0, True), (1, 1, False), (2, 0, True), (2, 1, False), (3, 0, True), (3, 1, False)]
    assert all(s["clip_fraction_on_policy"] == 0.0 for s in steps if s["on_policy"])
