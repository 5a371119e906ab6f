"""PPOBRTrainer with tiny models (a few seconds each), on every TRL line: TRL 1.12's subclass of
TRL's PPOTrainer, or beyond it the standalone one. The tests that compare with TRL's own
PPOTrainer need TRL 1.12 and skip elsewhere saying so."""

from __future__ import annotations

import copy
import json
import math
import random

import numpy as np
import pytest
import torch
from conftest import ScalarOnlySchedule

trl = pytest.importorskip("trl")
try:
    from trl.experimental.ppo import PPOConfig, PPOTrainer
except ImportError:
    PPOConfig = PPOTrainer = None

needs_trl_ppo = pytest.mark.skipif(PPOTrainer is None, reason=f"TRL {trl.__version__} has no PPOTrainer to "
                                   "compare with (removed in 1.13); this comparison needs TRL 1.12.x")

import ppobr_trl.ppo as ppo_module  # noqa: E402
from ppobr.schedules import ConstantSchedule, PPOBRSchedule  # noqa: E402
from ppobr_trl import PPOBRConfig, PPOBRTrainer, RewardFunctionModel  # noqa: E402
from ppobr_trl.ppo import SCHEDULE_FILE  # noqa: E402
from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2, tiny_value_model, warm_up  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def parts():
    tok = char_tokenizer()
    base = tiny_gpt2(tok, seed=0)
    warm_up(base, tok, steps=60)
    ds = prompt_dataset(tok, 32).remove_columns(["prompt"])
    return tok, base, ds


def make(cls, parts, out, *, reward_fn=addition_reward, episodes=12, save_steps=None, **kw):
    tok, base, ds = parts
    np.random.seed(0)
    random.seed(0)
    torch.manual_seed(0)
    cfg = (PPOConfig if cls is PPOTrainer else PPOBRConfig)(
        output_dir=str(out), per_device_train_batch_size=4, gradient_accumulation_steps=1,
        num_mini_batches=2, num_ppo_epochs=2, total_episodes=episodes, response_length=4,
        stop_token="eos", report_to="none", num_sample_generations=0, seed=0,
        save_strategy="no" if save_steps is None else "steps", save_steps=save_steps or 500,
        logging_steps=1, disable_tqdm=True, learning_rate=3e-3, bf16=False)
    return cls(args=cfg, processing_class=tok, model=copy.deepcopy(base), ref_model=copy.deepcopy(base),
               reward_model=RewardFunctionModel(reward_fn, tok, prompts=ds["input_ids"]),
               train_dataset=ds, value_model=tiny_value_model(base), **kw)


def params(trainer):
    return [p.detach().clone() for p in trainer.model.parameters()]


def max_diff(a, b):
    return max(float((x - y).abs().max()) for x, y in zip(a, b))


class Recorder:
    """Spy on the loss: the epsilon every clipped_surrogate call really received."""

    def __init__(self, monkeypatch):
        self.calls = []
        real = ppo_module.clipped_surrogate

        def spy(new_lp, old_lp, adv, epsilon, **kw):
            self.calls.append(epsilon.detach().clone() if isinstance(epsilon, torch.Tensor) else epsilon)
            return real(new_lp, old_lp, adv, epsilon, **kw)

        monkeypatch.setattr(ppo_module, "clipped_surrogate", spy)


class TracedSchedule(PPOBRSchedule):
    """PPOBRSchedule that remembers every value it returned and every element-wise tensor."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.outputs: list[float] = []
        self.token_outputs: list[torch.Tensor] = []

    def update(self, signals):
        self.iterations = getattr(self, "iterations", []) + [signals.iteration]
        self.outputs.append(super().update(signals))
        return self.outputs[-1]

    def elementwise(self, entropy, max_entropy=None, action_dims=1):
        eps = super().elementwise(entropy, max_entropy=max_entropy, action_dims=action_dims)
        self.token_outputs.append(eps.clone())
        return eps


@needs_trl_ppo
def test_constant_schedule_reproduces_trl_ppo_exactly(parts, tmp_path):
    parent = make(PPOTrainer, parts, tmp_path / "parent")
    parent.train()
    ours = make(PPOBRTrainer, parts, tmp_path / "ours", epsilon=ConstantSchedule(0.2))
    ours.train()
    assert max_diff(params(parent), params(ours)) == 0.0
    # The trainer really moved: equality is not two untouched copies.
    assert max_diff(params(ours), [p.detach() for p in parts[1].parameters()]) > 1e-4
    # Every metric both log means the same: TRL's definitions (entropy and ratio over every
    # response position, padding included), not only the same name.
    shared = 0
    for a, b in zip(parent.state.log_history, ours.state.log_history):
        assert a["objective/scores"] == b["objective/scores"]
        for key in set(a) & set(b) - {"eps", "lr", "episode", "epoch", "step"}:
            shared += 1
            assert b[key] == pytest.approx(a[key], rel=1e-5, abs=1e-6), key
    assert shared >= 3 * 14


@pytest.mark.parametrize("prompts, save_at", [(32, 2), (8, 3)])  # mid-pass; past a reshuffle of the prompts
def test_resumed_run_equals_the_uninterrupted_one(parts, tmp_path, prompts, save_at):
    tok, base, ds = parts
    small = (tok, base, ds.select(range(prompts)))
    full = make(PPOBRTrainer, small, tmp_path / "a", episodes=20, save_steps=save_at,
                epsilon=PPOBRSchedule(window=1), token_level=True)
    full.train()
    resumed = make(PPOBRTrainer, small, tmp_path / "b", episodes=20, epsilon=PPOBRSchedule(window=1),
                   token_level=True)
    # the constructor seeds every generator; burn some so that only the checkpoint can restore them
    torch.rand(7), np.random.rand(3), random.random()
    resumed.train(resume_from_checkpoint=str(tmp_path / "a" / f"checkpoint-{save_at}"))
    assert resumed.state.global_step == full.state.global_step == 5
    assert max_diff(params(full), params(resumed)) == 0.0
    tail = [(h["objective/scores"], h["epsilon_mean"]) for h in full.state.log_history if "epsilon_mean" in h]
    again = [(h["objective/scores"], h["epsilon_mean"]) for h in resumed.state.log_history if "epsilon_mean" in h]
    assert again[-(5 - save_at):] == tail[-(5 - save_at):]


def test_token_level_with_equal_thresholds_equals_scalar_loss(parts, tmp_path):
    # lambda1 = lambda2 = 0 makes every per-token threshold exactly eps0: both must agree.
    parent = make(PPOBRTrainer, parts, tmp_path / "parent", epsilon=0.2)
    parent.train()
    token = make(PPOBRTrainer, parts, tmp_path / "tok",
                 epsilon=PPOBRSchedule(eps0=0.2, lambda1=0.0, lambda2=0.0), token_level=True)
    token.train()
    assert max_diff(params(parent), params(token)) == 0.0
    assert all("epsilon_mean" in h for h in token.state.log_history)


def test_token_loss_equals_scalar_loss_on_one_batch():
    torch.manual_seed(0)
    new_lp, old_lp, adv = torch.randn(3, 5) * 0.3, torch.randn(3, 5) * 0.3, torch.randn(3, 5)
    mask = torch.rand(3, 5) > 0.3
    scalar = ppo_module.clipped_surrogate(new_lp, old_lp, adv, 0.2, mask=mask)
    tensor = ppo_module.clipped_surrogate(new_lp, old_lp, adv, torch.full((3, 5), 0.2), mask=mask)
    assert float(scalar.loss) == float(tensor.loss)
    other = ppo_module.clipped_surrogate(new_lp, old_lp, adv, torch.full((3, 5), 0.05), mask=mask)
    assert float(other.loss) != float(scalar.loss)  # the test can see a different threshold


def test_loss_uses_the_schedules_threshold_every_iteration(parts, tmp_path, monkeypatch):
    rec = Recorder(monkeypatch)
    sched = TracedSchedule(window=1, temperature=0.5)
    trainer = make(PPOBRTrainer, parts, tmp_path / "run", episodes=16, epsilon=sched)
    trainer.train()
    per_iter = 2 * 2  # epochs x minibatches (one micro-batch each)
    assert len(sched.outputs) == 4 and len(rec.calls) == 4 * per_iter
    for i, eps in enumerate(sched.outputs):
        used = rec.calls[i * per_iter:(i + 1) * per_iter]
        assert used == [eps] * per_iter, f"iteration {i}: loss used {used}, schedule said {eps}"
    assert len(set(sched.outputs)) > 1, "the schedule never moved; the trace would prove nothing"
    logged = [h["epsilon"] for h in trainer.state.log_history if "epsilon" in h]
    assert logged == pytest.approx(sched.outputs)
    # PPO-BR's entropy signal is the per-token entropy of the distribution, in [0, log V].
    ent = [h["rollout_entropy"] for h in trainer.state.log_history]
    assert all(0.0 < e < math.log(len(parts[0])) for e in ent)


def test_token_mode_loss_gets_the_elementwise_thresholds(parts, tmp_path, monkeypatch):
    rec = Recorder(monkeypatch)
    sched = TracedSchedule(window=1)
    trainer = make(PPOBRTrainer, parts, tmp_path / "run", epsilon=sched, token_level=True)
    trainer.train()
    assert len(sched.token_outputs) == 3
    for i, full in enumerate(sched.token_outputs):
        for used in rec.calls[i * 4:(i + 1) * 4]:
            assert isinstance(used, torch.Tensor) and used.shape[1] == full.shape[1]
            # every row the loss saw is one of this iteration's rollout rows
            assert all(any(torch.equal(row, f) for f in full) for row in used)
        assert float(full.min()) >= sched.eps_min - 1e-7 and float(full.max()) <= sched.eps_max + 1e-7
    assert any(float(t.max() - t.min()) > 1e-4 for t in sched.token_outputs), "thresholds never differ per token"
    h = trainer.state.log_history[0]
    assert h["epsilon_min"] <= h["epsilon_mean"] <= h["epsilon_max"]


def test_checkpoint_then_resume_restores_the_schedule(parts, tmp_path):
    full = make(PPOBRTrainer, parts, tmp_path / "a", episodes=16, save_steps=1,
                epsilon=PPOBRSchedule(window=1))
    full.train()
    saved = json.loads((tmp_path / "a" / "checkpoint-2" / SCHEDULE_FILE).read_text())
    assert saved["iteration"] == 2

    resumed = make(PPOBRTrainer, parts, tmp_path / "b", episodes=16, epsilon=PPOBRSchedule(window=1))
    fresh_state = resumed.schedule.state_dict()
    step = resumed._resume(str(tmp_path / "a" / "checkpoint-2"))
    assert step == 2
    assert resumed.schedule.state_dict() == saved["schedule"] != fresh_state
    for p, q in zip(resumed.accelerator.unwrap_model(resumed.model).value_model.parameters(),
                    full.accelerator.unwrap_model(full.model).value_model.parameters()):
        assert p.shape == q.shape

    traced = TracedSchedule(window=1)
    resumed2 = make(PPOBRTrainer, parts, tmp_path / "c", episodes=16, epsilon=traced)
    resumed2.train(resume_from_checkpoint=str(tmp_path / "a" / "checkpoint-2"))
    assert resumed2.state.global_step == 4 and resumed2.ppobr_iteration == 4
    assert traced.iterations == [2, 3]  # it continued, it did not start over
    # The reward tracker carried on from the checkpoint: its range still covers the saved one.
    rw, saved_rw = traced.state_dict()["rewards"], saved["schedule"]["rewards"]
    assert rw["low"] <= saved_rw["low"] and rw["high"] >= saved_rw["high"]
    assert [h["epsilon"] for h in resumed2.state.log_history][-2:] == pytest.approx(traced.outputs)

    with pytest.raises(FileNotFoundError, match=SCHEDULE_FILE):
        make(PPOBRTrainer, parts, tmp_path / "d").train(resume_from_checkpoint=str(tmp_path))


def test_bad_inputs_fail_at_construction(parts, tmp_path):
    with pytest.raises(TypeError, match="EpsilonSchedule"):
        make(PPOBRTrainer, parts, tmp_path / "x", epsilon=object())
    with pytest.raises(ValueError, match="unknown schedule 'nonsense'"):  # a spec string is parsed
        make(PPOBRTrainer, parts, tmp_path / "x", epsilon="nonsense")
    with pytest.raises(TypeError, match="ElementwiseSchedule"):
        make(PPOBRTrainer, parts, tmp_path / "x", epsilon=ScalarOnlySchedule(), token_level=True)


@pytest.mark.parametrize("bad, err", [(lambda p, c: [float("nan")] * len(c), "finite"),
                                      (lambda p, c: [1.0], "exactly one float")])
def test_bad_rewards_stop_training_instead_of_zeroing(parts, tmp_path, bad, err):
    trainer = make(PPOBRTrainer, parts, tmp_path / "x", reward_fn=bad)
    with pytest.raises(ValueError, match=err):
        trainer.train()


def test_construction_seeds_numpy_so_minibatch_order_is_the_seeds(parts, tmp_path):
    """TRL's PPO shuffles minibatches with numpy's global generator and never seeds it; the
    same seed must give the same run whatever state numpy was left in (issue 28)."""
    tok, base, ds = parts
    perms = []
    for disturb in (3, 4):
        cfg = PPOBRConfig(output_dir=str(tmp_path / f"c{disturb}"), per_device_train_batch_size=4,
                        num_mini_batches=2, num_ppo_epochs=1, total_episodes=4, response_length=2,
                        report_to="none", num_sample_generations=0, seed=5, bf16=False)
        np.random.seed(disturb)  # what another process, or earlier code, left behind
        PPOBRTrainer(args=cfg, processing_class=tok, model=copy.deepcopy(base),
                     ref_model=copy.deepcopy(base),
                     reward_model=RewardFunctionModel(addition_reward, tok, prompts=ds["input_ids"]),
                     value_model=tiny_value_model(base), train_dataset=ds, epsilon=0.2)
        perms.append(np.random.permutation(16).tolist())
    assert perms[0] == perms[1]


def test_token_prob_rule_gives_each_token_its_bounds_from_the_rollout_probability(parts, tmp_path, monkeypatch):
    from ppobr.schedules import TokenProbabilitySchedule

    seen = []
    real = ppo_module.clipped_surrogate

    def spy(new_lp, old_lp, adv, epsilon, **kw):
        seen.append((old_lp.detach().clone(), epsilon, kw.get("epsilon_high"), kw["mask"].clone()))
        return real(new_lp, old_lp, adv, epsilon, **kw)

    monkeypatch.setattr(ppo_module, "clipped_surrogate", spy)
    sched = TokenProbabilitySchedule()
    trainer = make(PPOBRTrainer, parts, tmp_path / "run", epsilon=sched, token_level=True)
    trainer.train()
    assert len(seen) == 3 * 4
    for old_lp, low, high, mask in seen:
        want_low, want_high = sched.elementwise_from_logp(old_lp, mask)
        assert torch.equal(low, want_low) and torch.equal(high, want_high)
    assert any(float(h[m].max() - h[m].min()) > 1e-3 for _, _, h, m in seen), "bounds never differed per token"
    h = trainer.state.log_history[0]
    assert h["epsilon_min"] <= h["epsilon_mean"] <= h["epsilon_max"] and "epsilon_high_mean" in h


def test_clip_higher_reaches_the_loss_as_its_upper_threshold(parts, tmp_path, monkeypatch):
    from ppobr.schedules import ClipHigherSchedule

    highs = []
    real = ppo_module.clipped_surrogate

    def spy(new_lp, old_lp, adv, epsilon, **kw):
        highs.append((epsilon, kw.get("epsilon_high")))
        return real(new_lp, old_lp, adv, epsilon, **kw)

    monkeypatch.setattr(ppo_module, "clipped_surrogate", spy)
    trainer = make(PPOBRTrainer, parts, tmp_path / "run", epsilon=ClipHigherSchedule(0.2, 0.28))
    trainer.train()
    assert highs and set(highs) == {(0.2, 0.28)}
    assert trainer.state.log_history[0]["epsilon_high"] == pytest.approx(0.28)
