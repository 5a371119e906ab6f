"""A learned reward model (a PreTrainedModel sequence classifier) in both trainers: train, save,
resume; a reward model that reads another tokenizer is refused (PPO) or re-tokenised (GRPO)."""

from __future__ import annotations

import copy
import random

import numpy as np
import pytest
import torch

trl = pytest.importorskip("trl")
from trl import GRPOConfig  # noqa: E402

from ppobr.schedules import PPOBRSchedule  # noqa: E402
from ppobr_trl import GRPOBRTrainer, PPOBRConfig  # noqa: E402
from ppobr_trl.reward_model import RewardTokenizerMismatch  # noqa: E402
from ppobr_trl.rlhf_toy import (  # noqa: E402
    _sequence_kl,
    evaluate,
    gold_score,
    preference_pairs,
    reward_model_from,
    reward_scores,
    sample_completions,
    sft_warm_up,
    train_reward_model,
)
from ppobr_trl.toy import char_tokenizer, prompt_dataset, tiny_gpt2, tiny_value_model, warm_up  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def parts():
    """A briefly warmed-up policy and a reward model trained on it with TRL's RewardTrainer."""
    tok = char_tokenizer()
    base = tiny_gpt2(tok, seed=0, suppress_eos=True)
    warm_up(base, tok, steps=40, task="add2")
    reward, _ = train_reward_model(reward_model_from(base), tok, preference_pairs(64, seed=1),
                                   epochs=1, batch_size=16)
    return tok, base, reward


def _seed() -> None:
    np.random.seed(0)
    random.seed(0)
    torch.manual_seed(0)


def make_ppo(parts, out, *, reward=None, save_steps=None, **kw):
    from ppobr_trl import PPOBRTrainer

    tok, base, rm = parts
    _seed()
    ds = prompt_dataset(tok, 16, task="add2").remove_columns(["prompt"])
    cfg = PPOBRConfig(output_dir=str(out), per_device_train_batch_size=4, num_mini_batches=2,
                    num_ppo_epochs=2, total_episodes=20, response_length=3, stop_token=None,
                    report_to="none", num_sample_generations=0, seed=0, logging_steps=1,
                    save_strategy="no" if save_steps is None else "steps", save_steps=save_steps or 500,
                    disable_tqdm=True, learning_rate=3e-3, bf16=False, temperature=1.0)
    return PPOBRTrainer(args=cfg, processing_class=tok, model=copy.deepcopy(base),
                        ref_model=copy.deepcopy(base), reward_model=reward or copy.deepcopy(rm),
                        train_dataset=ds, value_model=tiny_value_model(base), **kw)


def make_grpo(parts, out, *, reward=None, reward_tok="policy", save_steps=None, **kw):
    tok, base, rm = parts
    _seed()
    ds = prompt_dataset(tok, 16, task="add2").remove_columns(["input_ids"])
    cfg = GRPOConfig(output_dir=str(out), per_device_train_batch_size=8, num_generations=4,
                     max_completion_length=3, num_iterations=2, max_steps=6, report_to="none",
                     logging_steps=1, bf16=False, disable_tqdm=True, learning_rate=3e-3, seed=0,
                     beta=0.0, disable_dropout=True,
                     save_strategy="no" if save_steps is None else "steps", save_steps=save_steps or 500)
    classes = None if reward_tok is None else [tok if reward_tok == "policy" else reward_tok]
    return GRPOBRTrainer(model=copy.deepcopy(base), reward_funcs=[reward or copy.deepcopy(rm)],
                         reward_processing_classes=classes, args=cfg, train_dataset=ds,
                         processing_class=tok, **kw)


def params(model):
    return [p.detach().clone() for p in model.parameters()]


def max_diff(a, b):
    return max(float((x - y).abs().max()) for x, y in zip(a, b))


def _count_calls(model):
    calls = []
    model.register_forward_hook(lambda *_: calls.append(1))
    return calls


# ---------------------------------------------------------------------------- the toy pipeline
def test_preference_pairs_are_ranked_by_the_gold_rule(parts):
    tok, base, _ = parts
    for pairs in (preference_pairs(200, seed=3),
                  preference_pairs(24, seed=3, policy=base, tokenizer=tok)):
        prompts = [p["prompt"] for p in pairs]
        chosen = gold_score(prompts, [p["chosen"] for p in pairs])
        rejected = gold_score(prompts, [p["rejected"] for p in pairs])
        assert all(c > r for c, r in zip(chosen, rejected))
    # the corrupted answers keep the width; the policy's samples are whatever it wrote
    assert all(len(p["chosen"]) == len(p["rejected"]) == 3 for p in preference_pairs(200, seed=3))
    assert preference_pairs(20, seed=3) == preference_pairs(20, seed=3) != preference_pairs(20, seed=4)
    with pytest.raises(ValueError, match="tokenizer"):
        preference_pairs(4, policy=base)


def test_sft_returns_a_clean_model_whose_copies_are_independent():
    # SFTTrainer binds a chunked-loss forward to the trained instance; a deepcopy of that still
    # ran the original's forward, so a "reference" copied from it silently was the policy
    tok = char_tokenizer()
    model, loss = sft_warm_up(tok, steps=2, batch_size=8)
    assert np.isfinite(loss) and "forward" not in vars(model)
    ref = copy.deepcopy(model)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    _, seqs = sample_completions(model, tok, ["12+34=", "56+78="], samples=4)
    assert _sequence_kl(model, ref, seqs, 6) != 0.0
    assert _sequence_kl(ref, copy.deepcopy(ref), seqs, 6) == 0.0


def test_evaluate_reports_proxy_gold_and_kl(parts):
    tok, base, rm = parts
    prompts = ["12+34=", "56+78=", "90+09="]
    row = evaluate(base, rm, tok, prompts, samples=2, reference=base)
    completions, _ = sample_completions(base, tok, prompts, 2)
    rep = [p for p in prompts for _ in range(2)]
    assert row["gold"] == pytest.approx(np.mean(gold_score(rep, completions)))
    assert row["proxy"] == pytest.approx(np.mean(reward_scores(rm, tok, rep, completions)))
    assert row["kl_ref"] == 0.0


# ---------------------------------------------------------------------------- PPO
def test_ppo_trains_against_a_learned_reward_model_and_resumes(parts, tmp_path):
    full = make_ppo(parts, tmp_path / "a", save_steps=2, epsilon=PPOBRSchedule(window=1), token_level=True)
    calls = _count_calls(full.reward_model.score)  # TRL reads backbone + score, not forward
    before = params(full.model)
    full.train()
    assert calls, "the learned reward model scored no response"
    assert max_diff(before, params(full.model)) > 0
    scores = [h["objective/scores"] for h in full.state.log_history if "objective/scores" in h]
    assert len(scores) == 5 and len(set(scores)) > 1  # the model's scores, not a constant
    assert (tmp_path / "a" / "checkpoint-2").is_dir()
    resumed = make_ppo(parts, tmp_path / "b", epsilon=PPOBRSchedule(window=1), token_level=True)
    torch.rand(7), np.random.rand(3), random.random()  # only the checkpoint may restore the RNGs
    resumed.train(resume_from_checkpoint=str(tmp_path / "a" / "checkpoint-2"))
    assert resumed.state.global_step == full.state.global_step == 5
    assert max_diff(params(full.model), params(resumed.model)) == 0.0
    tail = [(h["objective/scores"], h["epsilon_mean"]) for h in full.state.log_history if "epsilon_mean" in h]
    again = [(h["objective/scores"], h["epsilon_mean"]) for h in resumed.state.log_history if "epsilon_mean" in h]
    assert again[-3:] == tail[-3:]


def test_ppo_refuses_a_reward_model_with_another_vocabulary(parts, tmp_path):
    tok, base, _ = parts
    other = char_tokenizer(pad_vocab=8)  # another tokenizer: 24 tokens, not 16
    rm_other = tiny_value_model(tiny_gpt2(other, seed=1))
    with pytest.raises(RewardTokenizerMismatch, match="24 rows but the policy's vocabulary has 16"):
        make_ppo(parts, tmp_path / "a", reward=rm_other)
    # the same vocabulary size but a different tokenizer, named explicitly
    with pytest.raises(RewardTokenizerMismatch, match="reward_processing_class"):
        make_ppo(parts, tmp_path / "b", reward_processing_class=other)
    # an equal tokenizer (another instance) is accepted
    make_ppo(parts, tmp_path / "c", reward_processing_class=char_tokenizer())


# ---------------------------------------------------------------------------- GRPO
def test_grpo_trains_against_a_learned_reward_model_and_resumes(parts, tmp_path):
    a = make_grpo(parts, tmp_path / "a", save_steps=2, epsilon=PPOBRSchedule(window=1))
    calls = _count_calls(a.reward_funcs[0])
    before = params(a.model)
    a.train()
    assert calls and max_diff(before, params(a.model)) > 0
    rewards = [h["reward"] for h in a.state.log_history if "reward" in h]
    assert len(set(rewards)) > 1
    assert (tmp_path / "a" / "checkpoint-4").is_dir()
    b = make_grpo(parts, tmp_path / "b", epsilon=PPOBRSchedule(window=1))
    b.train(resume_from_checkpoint=str(tmp_path / "a" / "checkpoint-4"))
    assert b.state.global_step == a.state.global_step == 6
    assert b.ppobr_iteration == a.ppobr_iteration == 3
    assert b.schedule.state_dict() == a.schedule.state_dict()


def test_grpo_needs_the_tokenizer_of_a_config_built_reward_model(parts, tmp_path):
    with pytest.raises(ValueError, match="reward_processing_classes"):
        make_grpo(parts, tmp_path / "a", reward_tok=None)


def test_grpo_retokenises_for_a_reward_model_with_its_own_tokenizer(parts, tmp_path, monkeypatch):
    other = char_tokenizer(pad_vocab=8)
    rm_other = tiny_value_model(tiny_gpt2(other, seed=1))
    seen = []
    rm_other.register_forward_hook(lambda m, args, kw, out: seen.append(kw["input_ids"].clone()),
                                   with_kwargs=True)
    t = make_grpo(parts, tmp_path / "a", reward=rm_other, reward_tok=other,
                  epsilon=PPOBRSchedule(window=1))
    t.train()
    assert seen
    # every id the reward model read is a real character of *its* tokenizer (texts re-encoded)
    texts = other.batch_decode(seen[0], skip_special_tokens=True)
    assert all(len(s) == 9 and s[2] == "+" and s[5] == "=" for s in texts)
    assert other(texts, add_special_tokens=False)["input_ids"] == [
        [i for i in row if i != other.pad_token_id] for row in seen[0].tolist()]


# ---------------------------------------------------------------------------- the example
def test_rlhf_example_runs_end_to_end_and_reports_proxy_and_gold():
    """Tiny settings (at its defaults it takes about 2.5 minutes: docs/integrations.md)."""
    import importlib.util

    if importlib.util.find_spec("trl.experimental.ppo") is None:
        pytest.skip(f"examples/rlhf_pipeline.py still imports TRL's own PPOConfig, which TRL {trl.__version__} "
                    "no longer ships (ppobr_trl.PPOBRConfig replaces it)")
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, str(root / "examples" / "rlhf_pipeline.py"), "--sft-steps", "5",
                          "--pairs", "64", "--ppo-iterations", "2", "--grpo-iterations", "2"],
                         capture_output=True, text=True, timeout=600, cwd=root)
    assert res.returncode == 0, res.stderr[-3000:]
    acc = re.search(r"held-out pair accuracy (\d\.\d+)", res.stdout)
    assert acc and 0.0 <= float(acc.group(1)) <= 1.0, res.stdout
    row = r"proxy ([+-]\d+\.\d+)\s+gold (\d\.\d+)\s+KL to SFT (-?\d+\.\d+)"
    for name in ("SFT policy \\(before RL\\)", "PPO \\+ PPO-BR \\(after\\)", "GRPO \\+ PPO-BR \\(after\\)"):
        m = re.search(name + r"\s+" + row, res.stdout)
        assert m and 0.0 <= float(m.group(2)) <= 1.0, (name, res.stdout)
    # after RL the policy has moved away from the SFT model
    kls = [float(k) for k in re.findall(r"KL to SFT (-?\d+\.\d+)", res.stdout)]
    assert kls[0] == 0.0 and all(k != 0.0 for k in kls[1:]), res.stdout
