"""Which bound clipped: clip_fraction_low / clip_fraction_high and dual-clip's floor, at every
optimizer step of PPOBRTrainer and GRPOBRTrainer, on-policy steps apart from off-policy ones
(issue 50, item 3). The batches are built so that every ratio is known and the shares can be
counted by hand."""

from __future__ import annotations

import copy
import math
import random

import numpy as np
import pytest
import torch

from ppobr.functional import clipped_objective, dual_clipped_objective
from ppobr_trl._common import CLIP_SIDES, ClipSteps, check_dual_clip, clip_sides

torch.set_num_threads(1)

# One row, four real tokens and one padding token: (ratio, advantage) and, counted by hand with
# eps 0.2 (bounds 0.8, 1.2) and dual-clip c 3, the bound that is the objective's active term.
ROW = [(0.7, -1.0),   # low: the ratio fell below 0.8 on a negative advantage
       (1.3, +1.0),   # high: above 1.2 on a positive advantage
       (3.5, -1.0),   # dual-clip's floor: above c on a negative advantage (no clip without c)
       (1.0, +1.0)]   # inside the range
PAD = (0.5, -1.0)     # would count as low if the mask let it


def test_clip_sides_by_hand():
    ratio = torch.tensor([0.7, 0.9, 1.0, 1.3, 3.5, 0.7, 1.3, 3.5])
    adv = torch.tensor([-1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0, 2.0])
    low, high, floor = clip_sides(ratio, adv, 0.8, 1.2, 3.0)
    assert low.tolist() == [True, False, False, False, False, False, False, False]
    # 0.7 on a positive advantage and 1.3 on a negative one: the unclipped term is the smaller
    assert high.tolist() == [False, False, False, True, False, False, False, True]
    assert floor.tolist() == [False, False, False, False, True, False, False, False]
    assert not clip_sides(ratio, adv, 0.8, 1.2)[2].any()  # no floor without dual-clip
    # where no side is active, the objective is the unclipped r * A (the gradient flows)
    free = ~(low | high | floor)
    assert torch.equal(dual_clipped_objective(ratio, adv, 0.8, 1.2, 3.0)[0][free], (ratio * adv)[free])
    assert not torch.equal(clipped_objective(ratio, adv, 0.8, 1.2)[~free], (ratio * adv)[~free])
    # per-token bounds broadcast: a wide bound on the first token stops it clipping
    low_t, _, _ = clip_sides(ratio, adv, torch.tensor([0.5] + [0.8] * 7), 1.2)
    assert not low_t.any()


def test_dual_clip_c_is_checked():
    assert check_dual_clip(None) is None and check_dual_clip(3) == 3.0
    for bad in (1.0, 0.5, float("nan"), True, "3"):
        with pytest.raises(ValueError, match="dual_clip_c"):
            check_dual_clip(bad)


def test_clip_steps_average_micro_batches_and_count_steps_within_a_batch():
    steps = ClipSteps()
    steps.add(0, (0, 0), True, {"clip_fraction_low": 0.0})
    steps.add(0, (0, 1), False, {"clip_fraction_low": 0.2})
    steps.add(0, (0, 1), False, {"clip_fraction_low": 0.4})  # same step: a second micro-batch
    steps.add(1, (0, 0), True, {"clip_fraction_low": 0.0})
    assert [(s["iteration"], s["step_in_iteration"], s["on_policy"]) for s in steps.steps] == [
        (0, 0, True), (0, 1, False), (1, 0, True)]
    assert steps.steps[1]["clip_fraction_low"] == pytest.approx(0.3)


# ---------------------------------------------------------------------------------------- PPO
def _ppo_trainer(tmp_path, lr=0.0, **kw):
    pytest.importorskip("trl")
    from ppobr_trl import PPOBRConfig, PPOBRTrainer, RewardFunctionModel
    from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2, tiny_value_model

    tok = char_tokenizer()
    base = tiny_gpt2(tok, seed=0)
    ds = prompt_dataset(tok, 8).remove_columns(["prompt"])
    torch.manual_seed(0)
    cfg = PPOBRConfig(output_dir=str(tmp_path), per_device_train_batch_size=4, num_mini_batches=2,
                    num_ppo_epochs=2, total_episodes=8, response_length=5, report_to="none",
                    num_sample_generations=0, seed=0, learning_rate=lr, bf16=False, disable_tqdm=True)
    return tok, PPOBRTrainer(args=cfg, processing_class=tok, model=copy.deepcopy(base),
                             ref_model=copy.deepcopy(base),
                             reward_model=RewardFunctionModel(addition_reward, tok, prompts=ds["input_ids"]),
                             value_model=tiny_value_model(base), train_dataset=ds, **kw)


def _ppo_batch(trainer, tok):
    """Four identical rows whose ratios and advantages are ROW + PAD, against the model's own
    log-probs (learning rate 0: every optimizer step sees the same ratios)."""
    import ppobr_trl.ppo as ppo

    ids = [i for i in range(len(tok)) if i not in (tok.pad_token_id, tok.eos_token_id)]
    ctx, n = 3, len(ROW) + 1
    qr = torch.tensor([ids[:ctx + n]] * 4)
    responses = qr[:, ctx:]
    with torch.no_grad():
        out, _ = ppo.forward_policy_and_value(trainer.model, qr, tok.pad_token_id)
        logits = out.logits[:, ctx - 1:-1] / (trainer.args.temperature + 1e-7)
        new_lp = ppo.selective_log_softmax(logits, responses)
    ratio = torch.tensor([r for r, _ in ROW + [PAD]]).expand(4, n)
    adv = torch.tensor([a for _, a in ROW + [PAD]]).expand(4, n).clone()
    padding = torch.tensor([False] * len(ROW) + [True]).expand(4, n).clone()
    zeros = torch.zeros(4, n)
    rollout = ppo._Rollout(
        query_responses=qr, responses=responses, context_length=ctx, logprobs=new_lp - ratio.log(),
        ref_logprobs=new_lp, values=zeros, scores=torch.zeros(4), entropy=zeros, padding_mask=padding,
        padding_mask_p1=padding, sequence_lengths=torch.full((4,), len(ROW) - 1), vocab_size=len(tok))
    return rollout, adv, zeros


@pytest.mark.parametrize("c", [None, 3.0])
def test_ppo_logs_each_bound_apart_at_every_optimizer_step(tmp_path, c):
    tok, trainer = _ppo_trainer(tmp_path, epsilon=0.2, dual_clip_c=c)
    rollout, adv, returns = _ppo_batch(trainer, tok)
    stats = trainer._ppo_epochs(rollout, adv, returns, (0.2, None))
    logged = trainer._clip_sides_by_step(stats)
    steps = trainer.clip_steps.steps
    assert [(s["step_in_iteration"], s["on_policy"]) for s in steps] == [
        (0, True), (1, False), (2, False), (3, False)]  # 2 epochs x 2 minibatches
    floor = 0.25 if c else 0.0
    for s in steps:  # one token of four real ones on each side; the padding token never counts
        assert (s["clip_fraction_low"], s["clip_fraction_high"], s["dual_clip_fraction"]) == pytest.approx(
            (0.25, 0.25, floor), abs=1e-7)
        assert s["clip_fraction"] == pytest.approx(0.5, abs=1e-7)  # TRL's pg_clipfrac: low or high
    want = {"clip_fraction_low/on_policy": 0.25, "clip_fraction_low/off_policy": 0.25,
            "clip_fraction_high/on_policy": 0.25, "clip_fraction_high/off_policy": 0.25}
    if c:
        want.update({"dual_clip_fraction/on_policy": 0.25, "dual_clip_fraction/off_policy": 0.25})
    assert logged == pytest.approx(want, abs=1e-7)
    # the loss, by hand: -mean(min(rA, clip(r)A)) = -(-0.8 + 1.2 - 3.5 + 1) / 4; dual-clip lifts
    # the third token's -3.5 to c * A = -3
    assert float(stats["pg_loss"].mean()) == pytest.approx(0.4 if c else 0.525, abs=1e-6)


def test_ppo_training_logs_the_sides_and_keeps_every_step(tmp_path):
    from ppobr.schedules import PPOBRSchedule

    tok, trainer = _ppo_trainer(tmp_path, lr=3e-2, epsilon=PPOBRSchedule(), dual_clip_c=3.0)
    trainer.train()
    logs = [h for h in trainer.state.log_history if "objective/scores" in h]
    assert len(logs) == 2
    steps = trainer.clip_steps.steps
    assert [(s["iteration"], s["step_in_iteration"], s["on_policy"]) for s in steps] == [
        (i, j, j == 0) for i in range(2) for j in range(4)]
    for i, h in enumerate(logs):
        mine = [s for s in steps if s["iteration"] == i]
        for name in CLIP_SIDES:
            assert h[f"{name}/on_policy"] == pytest.approx(mine[0][name], abs=1e-7)
            assert h[f"{name}/off_policy"] == pytest.approx(np.mean([s[name] for s in mine[1:]]), abs=1e-7)
        # low and high are disjoint halves of TRL's own clip fraction
        for s in mine:
            assert s["clip_fraction_low"] + s["clip_fraction_high"] == pytest.approx(s["clip_fraction"], abs=1e-6)
        assert h["clip_fraction/on_policy"] == pytest.approx(mine[0]["clip_fraction"], abs=1e-7)
    on = [s for s in steps if s["on_policy"]]
    assert all(s["clip_fraction_low"] == s["clip_fraction_high"] == 0.0 for s in on)  # ratio 1
    off = [s for s in steps if not s["on_policy"]]
    # the learning rate is large enough that both bounds bind: the sums above compare something
    assert max(s["clip_fraction_low"] for s in off) > 0 and max(s["clip_fraction_high"] for s in off) > 0


# --------------------------------------------------------------------------------------- GRPO
def _grpo_trainer(tmp_path, delta=None):
    pytest.importorskip("trl")
    from trl import GRPOConfig

    from ppobr_trl import GRPOBRTrainer, grpo_reward
    from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2

    tok = char_tokenizer()
    np.random.seed(0)
    random.seed(0)
    torch.manual_seed(0)
    cfg = GRPOConfig(output_dir=str(tmp_path), per_device_train_batch_size=4, num_generations=2,
                     max_completion_length=4, num_iterations=2, max_steps=4, report_to="none",
                     logging_steps=1, bf16=False, disable_tqdm=True, learning_rate=3e-3, seed=0,
                     beta=0.0, loss_type="grpo", delta=delta, disable_dropout=True, save_strategy="no")
    return tok, GRPOBRTrainer(model=tiny_gpt2(tok, seed=0), reward_funcs=[grpo_reward(addition_reward)],
                              args=cfg, train_dataset=prompt_dataset(tok, 8).remove_columns(["input_ids"]),
                              processing_class=tok, epsilon=0.2)


@pytest.mark.parametrize("delta", [None, 3.0])
def test_grpo_files_each_bound_from_a_batch_with_known_ratios(tmp_path, delta):
    """Two sequences: the first with advantage -1 and ratios 0.7, 3.5, 1.0; the second with +1
    and 1.3, 0.7, 1.0; the fourth token of each is padding. Of six real tokens one is below the
    low bound on a negative advantage, one above the high bound on a positive one, and one above
    TRL's ``delta`` (dual-clip's c) on a negative one."""
    tok, trainer = _grpo_trainer(tmp_path, delta)
    ids = [i for i in range(len(tok)) if i not in (tok.pad_token_id, tok.eos_token_id)]
    prompt = torch.tensor([ids[:3], ids[3:6]])
    completion = torch.tensor([ids[6:10], ids[10:14]])
    mask = torch.tensor([[1, 1, 1, 0], [1, 1, 1, 0]])
    trainer.model.train()
    with torch.no_grad():
        logps, _, _ = trainer._get_per_token_logps_and_entropies(
            trainer.model, torch.cat([prompt, completion], 1), torch.ones(2, 7, dtype=torch.long), 4)
    ratio = torch.tensor([[0.7, 3.5, 1.0, 0.5], [1.3, 0.7, 1.0, 1.5]])
    adv = torch.tensor([-1.0, 1.0])
    inputs = {"prompt_ids": prompt, "prompt_mask": torch.ones_like(prompt), "completion_ids": completion,
              "completion_mask": mask, "advantages": adv, "old_per_token_logps": logps - ratio.log(),
              "num_items_in_batch": mask.sum()}
    trainer.current_gradient_accumulation_steps = 1  # what Trainer's loop sets before a loss call
    loss = trainer._compute_loss(trainer.model, inputs)
    metrics = trainer._metrics["train"]
    assert "clip_fraction_low/on_policy" not in metrics  # global step 0 != the generation step: off-policy
    assert metrics["clip_fraction_low/off_policy"] == pytest.approx([1 / 6], abs=1e-7)
    assert metrics["clip_fraction_high/off_policy"] == pytest.approx([1 / 6], abs=1e-7)
    # TRL's own two numbers agree with ours
    assert metrics["clip_ratio/low_mean"] == pytest.approx(metrics["clip_fraction_low/off_policy"], abs=1e-7)
    assert metrics["clip_ratio/high_mean"] == pytest.approx(metrics["clip_fraction_high/off_policy"], abs=1e-7)
    if delta is None:
        assert "dual_clip_fraction/off_policy" not in metrics
    else:
        assert metrics["dual_clip_fraction/off_policy"] == pytest.approx([1 / 6], abs=1e-7)
    step = trainer.clip_steps.steps[-1]
    assert step["on_policy"] is False
    assert step["dual_clip_fraction"] == pytest.approx(1 / 6 if delta else 0.0, abs=1e-7)
    # TRL's delta is dual-clip's floor: its loss is -mean_seq(mean_tok(dual_clipped_objective))
    obj = (dual_clipped_objective(ratio, adv[:, None], 0.8, 1.2, delta)[0] if delta
           else clipped_objective(ratio, adv[:, None], 0.8, 1.2))
    want = -((obj * mask).sum(1) / mask.sum(1)).mean()
    assert float(loss) == pytest.approx(float(want), abs=1e-6)
    assert float(want) == pytest.approx(((0.8 + (3.0 if delta else 3.5) + 1.0) - (1.2 + 0.7 + 1.0)) / 6)


def test_grpo_training_keeps_every_step_on_and_off_policy_apart(tmp_path):
    tok, trainer = _grpo_trainer(tmp_path, delta=3.0)
    trainer.train()
    logs = [h for h in trainer.state.log_history if "clip_ratio/region_mean" in h]
    steps = trainer.clip_steps.steps
    assert len(logs) == len(steps) == 4  # logging_steps=1, one micro-batch a step
    assert [(s["iteration"], s["step_in_iteration"], s["on_policy"]) for s in steps] == [
        (0, 0, True), (0, 1, False), (1, 0, True), (1, 1, False)]
    for h, s in zip(logs, steps):
        where = "on_policy" if s["on_policy"] else "off_policy"
        other = "off_policy" if s["on_policy"] else "on_policy"
        for name in CLIP_SIDES:
            assert h[f"{name}/{where}"] == pytest.approx(s[name], abs=1e-7)
            assert f"{name}/{other}" not in h
        assert h["clip_fraction_low/" + where] == pytest.approx(h["clip_ratio/low_mean"], abs=1e-7)
        assert h["clip_fraction_high/" + where] == pytest.approx(h["clip_ratio/high_mean"], abs=1e-7)
        if s["on_policy"]:  # the generating policy itself: ratio 1, nothing can clip
            assert s["clip_fraction_low"] == s["clip_fraction_high"] == s["dual_clip_fraction"] == 0.0
    assert all(math.isfinite(s["clip_fraction_low"]) for s in steps)
