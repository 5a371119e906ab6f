"""PPOBRTrainer beyond TRL 1.12 (StandalonePPOBRTrainer: the loop on transformers + accelerate)
held against TRL 1.12's own PPOTrainer: the same configuration fields, the same loss and
gradient on the same batch, the same run. Needs TRL 1.12 (the only line with TRL's PPO); the
tests that need no TRL PPO run on every line (test_trl_ppo_standalone.py)."""

from __future__ import annotations

import copy
import dataclasses
import random

import numpy as np
import pytest
import torch

trl = pytest.importorskip("trl")
try:
    from trl.experimental.ppo import PPOConfig, PPOTrainer
except ImportError:
    pytest.skip(f"TRL {trl.__version__} has no PPOTrainer to compare with (removed in 1.13); these tests "
                "need the 1.12.x line: pip install -e '.[trl-ppo]'", allow_module_level=True)

import ppobr_trl.ppo as ppo_module  # noqa: E402
from ppobr.schedules import ConstantSchedule  # noqa: E402
from ppobr_trl import PPOBRConfig, RewardFunctionModel, StandalonePPOBRTrainer  # noqa: E402
from ppobr_trl.ppo_config import PPO_FIELDS  # noqa: E402
from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2, tiny_value_model, warm_up  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def parts():
    tok = char_tokenizer()
    base = tiny_gpt2(tok, seed=0)
    warm_up(base, tok, steps=60)
    ds = prompt_dataset(tok, 32).remove_columns(["prompt"])
    return tok, base, ds


CONFIG = dict(per_device_train_batch_size=4, gradient_accumulation_steps=1, num_mini_batches=2, num_ppo_epochs=2,
              total_episodes=12, response_length=4, stop_token="eos", report_to="none", num_sample_generations=0,
              seed=0, logging_steps=1, disable_tqdm=True, learning_rate=3e-3, bf16=False, save_strategy="no")


def make(cls, config_cls, parts, out, **kw):
    tok, base, ds = parts
    np.random.seed(0)
    random.seed(0)
    torch.manual_seed(0)
    cfg = config_cls(output_dir=str(out), **{**CONFIG, **kw.pop("config", {})})
    return cls(args=cfg, processing_class=tok, model=copy.deepcopy(base), ref_model=copy.deepcopy(base),
               reward_model=RewardFunctionModel(addition_reward, tok, prompts=ds["input_ids"]),
               train_dataset=ds, value_model=tiny_value_model(base), **kw)


def test_the_config_has_trls_ppo_fields_and_defaults(tmp_path):
    base = {f.name for f in dataclasses.fields(PPOConfig.__mro__[-2])}  # TrainingArguments
    trl_own = [f.name for f in dataclasses.fields(PPOConfig) if f.name not in base]
    assert sorted(PPO_FIELDS) == sorted(trl_own)
    ours, theirs = PPOBRConfig(output_dir=str(tmp_path), bf16=False), PPOConfig(output_dir=str(tmp_path), bf16=False)
    for name in PPO_FIELDS + ("learning_rate", "logging_steps", "bf16"):
        assert getattr(ours, name) == getattr(theirs, name), name
    with pytest.raises(ValueError, match="kl_estimator"):
        PPOBRConfig(output_dir=str(tmp_path), bf16=False, kl_estimator="k2")
    with pytest.raises(ValueError, match="stop_token or stop_token_id"):
        PPOBRConfig(output_dir=str(tmp_path), bf16=False, stop_token="eos", stop_token_id=3)


class _Stop(Exception):
    pass


def _trl_step(parts, tmp_path, monkeypatch, call):
    """TRL's PPOTrainer up to its ``call``-th backward (1: the first micro-batch, on the rollout's
    own parameters): the rollout it generated, the minibatch order it drew, the parameters that
    micro-batch ran on, the loss it backpropagated and the gradient of every parameter."""
    import trl.experimental.ppo.ppo_trainer as trl_ppo

    trainer = make(PPOTrainer, PPOConfig, parts, tmp_path / "trl")
    seen = {"calls": 0}
    real_gen, real_perm = trl_ppo.batch_generation, np.random.permutation

    def gen(*args, **kw):
        seen["queries"] = args[1].clone()
        seen["gen"] = real_gen(*args, **kw)
        return seen["gen"]

    def perm(n):
        seen.setdefault("perm", real_perm(n))
        return seen["perm"]

    def backward(loss, **kw):
        seen["calls"] += 1
        if seen["calls"] < call:
            return loss.backward()
        seen["params"] = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
        loss.backward()
        seen["loss"] = float(loss.detach())
        seen["grads"] = {n: p.grad.detach().clone() for n, p in trainer.model.named_parameters() if p.grad is not None}
        raise _Stop

    monkeypatch.setattr(trl_ppo, "batch_generation", gen)
    monkeypatch.setattr(np.random, "permutation", perm)
    monkeypatch.setattr(trainer.accelerator, "backward", backward)
    with pytest.raises(_Stop):
        trainer.train()
    monkeypatch.setattr(np.random, "permutation", real_perm)
    return seen


@pytest.mark.parametrize("kl_estimator, whiten, call", [("k1", False, 1), ("k1", False, 2), ("k3", True, 2)])
def test_loss_and_gradient_equal_trls_ppo_step_on_the_same_batch(parts, tmp_path, monkeypatch, kl_estimator,
                                                                 whiten, call):
    """GAE over tokens, whitened advantages, the per-token KL penalty, value clipping and the
    clipped surrogate: ours against TRL 1.12's PPOTrainer on the same micro-batch. Call 1 is
    the first (ratio 1); call 2 runs after an optimizer step, where both clips act."""
    # one minibatch: call 2 is the second epoch on the same prompts, after one optimizer step
    config = {"kl_estimator": kl_estimator, "whiten_rewards": whiten, "kl_coef": 0.2, "learning_rate": 3e-2,
              "cliprange_value": 0.05, "num_mini_batches": 1}
    if whiten:  # TRL whitens rewards only with >= 8 prompts per minibatch
        config.update(per_device_train_batch_size=16, total_episodes=16)
    for k, v in config.items():
        monkeypatch.setitem(CONFIG, k, v)
    theirs = _trl_step(parts, tmp_path, monkeypatch, call)

    ours = make(StandalonePPOBRTrainer, PPOBRConfig, parts, tmp_path / "ours", epsilon=0.2)
    monkeypatch.setattr(ppo_module, "generate_with_logits", lambda *a, **k: theirs["gen"])
    ours._generation_kwargs = {"max_new_tokens": ours.args.response_length, "do_sample": True}
    rollout = ours._rollout(theirs["queries"], None)  # on the initial parameters, as TRL's
    advantages, returns, _, _ = ours._advantages(rollout)
    ours.model.load_state_dict(theirs["params"])  # the parameters TRL's micro-batch ran on
    a = ours.args
    micro = a.local_mini_batch_size // a.per_device_train_batch_size
    mb, ga = divmod((call - 1) % (a.num_mini_batches * micro), micro)  # every epoch drew the same order
    idx = theirs["perm"][mb * a.local_mini_batch_size:(mb + 1) * a.local_mini_batch_size]
    idx = idx[ga * a.per_device_train_batch_size:(ga + 1) * a.per_device_train_batch_size]
    loss, terms = ours._micro_batch_loss(rollout, advantages, returns, (0.2, None), idx)
    loss.backward()
    assert float(loss) == pytest.approx(theirs["loss"], rel=1e-6, abs=1e-7)
    grads = {n: p.grad for n, p in ours.model.named_parameters() if p.grad is not None}
    assert grads.keys() == theirs["grads"].keys() and len(grads) > 10
    for name, g in grads.items():
        torch.testing.assert_close(g, theirs["grads"][name], rtol=1e-5, atol=1e-7, msg=name)
    assert max(float(g.abs().max()) for g in grads.values()) > 1e-3  # not a vanishing step
    if call > 1:  # the clips were in play
        assert float(terms["pg_clipfrac"]) > 0 and float(terms["vf_clipfrac"]) > 0


def test_constant_schedule_reproduces_trls_ppo_run(parts, tmp_path):
    parent = make(PPOTrainer, PPOConfig, parts, tmp_path / "parent")
    parent.train()
    ours = make(StandalonePPOBRTrainer, PPOBRConfig, parts, tmp_path / "ours", epsilon=ConstantSchedule(0.2))
    ours.train()
    p_parent = [p.detach() for p in parent.model.parameters()]
    p_ours = [p.detach() for p in ours.model.parameters()]
    assert max(float((a - b).abs().max()) for a, b in zip(p_parent, p_ours)) == 0.0
    assert max(float((a - b.detach()).abs().max()) for a, b in zip(p_ours, parts[1].parameters())) > 1e-4
    shared = 0
    for a, b in zip(parent.state.log_history, ours.state.log_history):
        for key in set(a) & set(b) - {"eps", "lr", "episode", "epoch", "step"}:
            shared += 1
            assert b[key] == pytest.approx(a[key], rel=1e-5, abs=1e-6), key
    assert shared >= 3 * 14


def test_both_lines_log_the_same_keys(parts, tmp_path):
    from ppobr.schedules import PPOBRSchedule
    from ppobr_trl import PPOBRTrainer

    keys = []
    for cls, cfg in ((PPOBRTrainer, PPOConfig), (StandalonePPOBRTrainer, PPOBRConfig)):
        t = make(cls, cfg, parts, tmp_path / cls.__name__, epsilon=PPOBRSchedule(), token_level=True)
        t.train()
        keys.append([sorted(h) for h in t.state.log_history])
    assert keys[0] == keys[1]
    assert "epsilon_mean" in keys[0][0] and "clip_fraction_low/off_policy" in keys[0][0]
