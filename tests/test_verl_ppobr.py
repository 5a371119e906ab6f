"""ppobr_verl against verl's own functions (issue 50, item 4): the registered ``ppobr`` loss
equals ``compute_policy_loss_vanilla`` at a constant threshold (loss, gradient, metrics), and
the hook's schedule state over steps, through a checkpoint. Needs verl (``.ci/verl`` builds an
environment with its pins); skipped elsewhere."""

from __future__ import annotations

import math
import os

import pytest
import torch

pytest.importorskip("verl")

from verl.trainer.ppo.core_algos import compute_policy_loss_vanilla, get_policy_loss_fn  # noqa: E402
from verl.workers.config.actor import ActorConfig  # noqa: E402

import ppobr_verl  # noqa: E402
from ppobr.schedules import ClipHigherSchedule, PPOBRSchedule, TokenProbabilitySchedule  # noqa: E402
from ppobr_verl import PPOBRHook, Thresholds  # noqa: E402


def _batch(seed=0, b=4, t=6):
    g = torch.Generator().manual_seed(seed)
    old = -torch.rand(b, t, generator=g) * 3
    new = (old + torch.randn(b, t, generator=g) * 0.6).requires_grad_(True)  # ratios well past any clip
    adv = torch.randn(b, t, generator=g)
    adv[0, 0] = -2.0
    with torch.no_grad():
        new[0, 0] = old[0, 0] + math.log(4.0)  # a ratio of 4 on a negative advantage: dual-clip's floor
    mask = torch.ones(b, t)
    mask[1, 4:] = 0
    mask[3, 2:] = 0
    return old, new, adv, mask


def _config(**kw):
    return ActorConfig(strategy="fsdp", rollout_n=1, ppo_micro_batch_size=2, **kw)


def test_the_loss_is_registered_under_its_name():
    assert get_policy_loss_fn("ppobr") is ppobr_verl.compute_policy_loss_ppobr


@pytest.mark.parametrize("mode", ["token-mean", "seq-mean-token-mean", "seq-mean-token-sum"])
@pytest.mark.parametrize("low, high", [(0.2, None), (0.2, 0.28)])
@pytest.mark.parametrize("weights", [False, True])
def test_constant_threshold_equals_verls_vanilla(mode, low, high, weights):
    config = _config(clip_ratio=low, clip_ratio_low=low, clip_ratio_high=high if high is not None else low)
    old, new, adv, mask = _batch()
    w = torch.rand(old.shape, generator=torch.Generator().manual_seed(1)) + 0.5 if weights else None
    want, want_m = compute_policy_loss_vanilla(old, new, adv, mask, mode, config, w)
    (g_want,) = torch.autograd.grad(want, new)
    ppobr_verl.install(Thresholds(low, high))
    got, got_m = ppobr_verl.compute_policy_loss_ppobr(old, new, adv, mask, mode, config, w)
    (g_got,) = torch.autograd.grad(got, new)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(g_got, g_want, rtol=1e-6, atol=1e-8)
    for key in ("actor/pg_clipfrac", "actor/ppo_kl", "actor/pg_clipfrac_lower"):
        assert got_m[key] == pytest.approx(want_m[key], abs=1e-7), key
    # the batch exercises every part: both clips and the floor
    assert want_m["actor/pg_clipfrac"] > 0.2 and want_m["actor/pg_clipfrac_lower"] > 0
    assert got_m["actor/ppobr_clip_fraction_low"] + got_m["actor/ppobr_clip_fraction_high"] == pytest.approx(
        got_m["actor/pg_clipfrac"], abs=1e-7)


def test_another_threshold_gives_another_loss():
    config = _config(clip_ratio=0.2)
    old, new, adv, mask = _batch()
    want, _ = compute_policy_loss_vanilla(old, new, adv, mask, "token-mean", config)
    ppobr_verl.install({"low": 0.1, "high": 0.1})
    got, got_m = ppobr_verl.compute_policy_loss_ppobr(old, new, adv, mask, "token-mean", config)
    assert abs(float(got) - float(want)) > 1e-4 and got_m["actor/ppobr_epsilon_low"] == 0.1


def test_per_token_bounds_from_the_old_token_probabilities():
    rule = TokenProbabilitySchedule()
    old, new, adv, mask = _batch()
    ppobr_verl.install(Thresholds(rule.value, getattr(rule, "value_high", None), token_rule=rule))
    got, _ = ppobr_verl.compute_policy_loss_ppobr(old, new, adv, mask, "token-mean", _config(clip_ratio=0.2))
    low, high = rule.elementwise_from_logp(old, mask.bool())
    ratio = torch.exp(torch.clamp(new - old, -20, 20))
    obj = torch.minimum(ratio * adv, torch.maximum(torch.minimum(ratio, 1 + high), 1 - low) * adv)
    obj = torch.where((adv < 0) & (3.0 * adv > obj), 3.0 * adv, obj)
    assert float(got) == pytest.approx(float(-(obj * mask).sum() / mask.sum()), rel=1e-6)


def test_no_thresholds_installed_is_an_error(monkeypatch):
    monkeypatch.setattr(ppobr_verl.loss, "_INSTALLED", None)
    old, new, adv, mask = _batch()
    with pytest.raises(RuntimeError, match="install"):
        ppobr_verl.compute_policy_loss_ppobr(old, new, adv, mask, "token-mean", _config(clip_ratio=0.2))


def _signals(i):
    return {"entropy": 1.2 - 0.05 * i, "rewards": [0.1 * i, 0.2 * i, 0.05], "step": i, "total_steps": 10}


def test_the_hook_steps_the_schedule_and_resumes_it(tmp_path):
    hook = PPOBRHook(PPOBRSchedule(window=2))
    first = [hook.step(**_signals(i)) for i in range(4)]
    assert hook.iteration == 4 and len({t["low"] for t in first}) > 1  # the threshold moves
    assert all(t["low"] == t["high"] for t in first)  # PPO-BR is symmetric
    folder = hook.save(str(tmp_path / "global_step_4"))
    rest = [hook.step(**_signals(i)) for i in range(4, 8)]

    resumed = PPOBRHook(PPOBRSchedule(window=2))
    resumed.load(str(tmp_path / "global_step_4"))
    assert resumed.iteration == 4 and folder.endswith("ppobr_schedule.json")
    assert [resumed.step(**_signals(i)) for i in range(4, 8)] == rest  # the same thresholds, continued
    fresh = PPOBRHook(PPOBRSchedule(window=2))
    assert [fresh.step(**_signals(i)) for i in range(4, 8)] != rest  # which a fresh schedule does not give
    with pytest.raises(FileNotFoundError, match="ppobr_schedule.json"):
        PPOBRHook(0.2).load(str(tmp_path))


def test_the_hook_carries_an_asymmetric_rule_to_the_loss():
    hook = PPOBRHook(ClipHigherSchedule(0.2, 0.28))
    t = hook.step(**_signals(0))
    assert t == {"low": pytest.approx(0.2), "high": pytest.approx(0.28)}
    assert ppobr_verl.install(t) == Thresholds(0.2, 0.28)
    with pytest.raises(ValueError, match="entropy"):
        hook.step(entropy=float("nan"), rewards=[], step=1, total_steps=10)


# ---------------------------------------------------------------------------- same-step delivery
def _dataproto(thresholds):
    from verl import DataProto

    from ppobr_verl.worker import attach

    b, t, p = 4, 3, 2
    batch = DataProto.from_dict(tensors={
        "input_ids": torch.randint(0, 10, (b, p + t)), "attention_mask": torch.ones(b, p + t, dtype=torch.long),
        "position_ids": torch.arange(p + t).repeat(b, 1), "responses": torch.randint(0, 10, (b, t)),
        "response_mask": torch.ones(b, t), "old_log_probs": torch.zeros(b, t), "advantages": torch.zeros(b, t)})
    return attach(batch, thresholds)


def test_each_steps_thresholds_reach_every_worker_mini_batch_with_the_batch():
    """The driver's path to the workers, with verl's own functions (DataProto.to_tensordict,
    left_right_2_no_padding, make_iterator, as RayPPOTrainer._update_actor and the worker use
    them): every mini-batch's loss call installs that step's thresholds."""
    pytest.importorskip("uvicorn")  # verl.workers imports its rollout server
    from verl.utils import tensordict_utils as tu
    from verl.workers.utils.padding import left_right_2_no_padding

    from ppobr_verl.worker import with_thresholds

    seen = []
    loss = with_thresholds(lambda config, model_output, data, dp_group=None: seen.append(ppobr_verl.installed()))
    hook = PPOBRHook(PPOBRSchedule(window=2))
    sent = []
    for step in range(3):
        sent.append(hook.step(**_signals(step)))
        td = left_right_2_no_padding(_dataproto(sent[-1]).to_tensordict())
        for mb in tu.make_iterator(td, mini_batch_size=2, epochs=1, seed=0, dataloader_kwargs={"shuffle": True}):
            loss(config=None, model_output=None, data=mb)
    assert len(seen) == 6 and len({t["low"] for t in sent}) > 1
    assert [(t.low, t.high) for t in seen] == [(s["low"], s["high"]) for s in sent for _ in range(2)]


def test_importing_the_worker_module_wraps_verls_ppo_loss_once():
    pytest.importorskip("uvicorn")
    import verl.workers.engine_workers as workers

    import ppobr_verl.worker as worker

    assert getattr(workers.ppo_loss, "_ppobr_thresholds", False)
    before = workers.ppo_loss
    worker.patch_engine_workers()
    assert workers.ppo_loss is before  # idempotent: never wrapped twice


# ---------------------------------------------------------------------------- the driver loop
class _VerlLoopStub:
    """The four RayPPOTrainer methods the mixin changes, as verl's fit() uses them (no Ray, no
    model): enough to check the order, the signals and the checkpoint round trip."""

    def __init__(self, folder, total_steps=6):
        from types import SimpleNamespace

        self.config = SimpleNamespace(trainer=SimpleNamespace(default_local_dir=str(folder)))
        self.global_steps, self.total_training_steps, self.sent = 0, total_steps, []

    def _compute_old_log_prob(self, batch):
        from verl import DataProto

        b, t = batch.batch["response_mask"].shape
        ent = torch.full((b, t), 1.0 - 0.1 * self.global_steps)
        return DataProto.from_dict(tensors={"old_log_probs": torch.zeros(b, t), "entropys": ent}), 0.0

    def _update_actor(self, batch):
        from verl import DataProto

        self.sent.append(dict(batch.meta_info["ppobr_thresholds"]))
        return DataProto(meta_info={"metrics": {}})

    def _save_checkpoint(self):
        os.makedirs(os.path.join(self.config.trainer.default_local_dir, f"global_step_{self.global_steps}"),
                    exist_ok=True)

    def _load_checkpoint(self):
        pass


def _fit(trainer, steps):
    from verl import DataProto

    out = []
    for _ in range(steps):
        trainer.global_steps += 1
        batch = DataProto.from_dict(tensors={"response_mask": torch.ones(4, 3),
                                             "token_level_scores": torch.rand(4, 3) * trainer.global_steps})
        trainer._compute_old_log_prob(batch)
        out.append(trainer._update_actor(batch).meta_info["metrics"])
    return out


def test_the_trainer_mixin_steps_once_per_update_and_resumes(tmp_path):
    pytest.importorskip("uvicorn")
    from ppobr_verl.trainer import PPOBRTrainerMixin

    class Trainer(PPOBRTrainerMixin, _VerlLoopStub):
        pass

    torch.manual_seed(0)
    full = Trainer(tmp_path / "a", ppobr_hook=PPOBRHook(PPOBRSchedule(window=2)))
    metrics = _fit(full, 3)
    full._save_checkpoint()
    assert (tmp_path / "a" / "global_step_3" / "ppobr_schedule.json").is_file()
    metrics += _fit(full, 3)
    assert full.ppobr_hook.iteration == 6 and len(full.sent) == 6
    assert [m["ppobr/epsilon_low"] for m in metrics] == [s["low"] for s in full.sent]
    assert len({s["low"] for s in full.sent}) > 1

    torch.manual_seed(0)
    _fit(Trainer(tmp_path / "scratch", ppobr_hook=PPOBRHook(PPOBRSchedule(window=2))), 3)  # same draws as above
    resumed = Trainer(tmp_path / "a", ppobr_hook=PPOBRHook(PPOBRSchedule(window=2)))
    resumed.global_steps = 3  # what verl's _load_checkpoint sets from global_step_3
    resumed._load_checkpoint()
    assert resumed.ppobr_hook.iteration == 3
    _fit(resumed, 3)
    assert resumed.sent == full.sent[3:]  # the same thresholds as the uninterrupted run
    with pytest.raises(RuntimeError, match="bypass_mode"):
        resumed._update_actor(None)
