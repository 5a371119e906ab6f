"""The token-entropy normaliser: relative to the initial policy by default, log V on request."""

from __future__ import annotations

import math

import pytest
import torch

from ppobr.schedules import PPOBRSchedule
from ppobr_trl import TokenEntropyNormaliser


def test_initial_reference_is_fixed_by_the_first_rollout_and_saved():
    n = TokenEntropyNormaliser()
    assert n.scale(0.8, 50_000) == 0.8 and n.scale(0.3, 50_000) == 0.8  # the first one sticks
    other = TokenEntropyNormaliser()
    other.load_state_dict(n.state_dict())
    assert other.reference == 0.8 and other.scale(5.0, 10) == 0.8
    assert TokenEntropyNormaliser("log_vocab").scale(0.8, 50_000) == pytest.approx(math.log(50_000))


def test_bad_normaliser_settings_are_clear_errors():
    with pytest.raises(ValueError, match="entropy_normaliser='logV'"):
        TokenEntropyNormaliser("logV")
    with pytest.raises(ValueError, match="finite"):
        TokenEntropyNormaliser().scale(float("nan"), 10)
    with pytest.raises(ValueError, match="entropy_normaliser='log_vocab'"):
        TokenEntropyNormaliser("initial").load_state_dict({"kind": "log_vocab", "reference": None})


def test_phi_relative_to_the_start_spans_the_range_log_v_cannot():
    # 1 nat of token entropy on a 151k vocabulary: log V leaves phi at 0.08 (epsilon <= 0.208)
    sched = PPOBRSchedule()
    h = torch.tensor([0.0, 0.5, 1.0, 2.0])
    log_v = sched.elementwise(h, max_entropy=math.log(151_000))
    rel = sched.elementwise(h, max_entropy=TokenEntropyNormaliser().scale(1.0, 151_000))
    assert float(log_v[:3].max()) < 0.209  # up to 1 nat, whatever the policy does
    assert rel.tolist() == pytest.approx([0.2, 0.2 * (1 + 0.5 * math.tanh(0.5)),
                                          0.2 * (1 + 0.5 * math.tanh(1.0)), 0.2 * (1 + 0.5 * math.tanh(1.0))])


pytest.importorskip("trl")


class Traced(PPOBRSchedule):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.signals = []

    def update(self, signals):
        self.signals.append(signals)
        return super().update(signals)


@pytest.mark.parametrize("normaliser", ["initial", "log_vocab"])
def test_grpo_on_a_32k_vocabulary_feeds_the_chosen_scale(tmp_path, normaliser):
    # The plumbing on a realistic vocabulary; that the threshold then moves across its range in
    # training is the lm-vocab benchmark (benchmarks/results/small-lm-vocab).
    from trl import GRPOConfig

    from ppobr_trl import GRPOBRTrainer, grpo_reward
    from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2

    torch.set_num_threads(1)
    tok = char_tokenizer(pad_vocab=32_000)
    assert len(tok) == 32_016
    cfg = GRPOConfig(output_dir=str(tmp_path), per_device_train_batch_size=8, num_generations=4,
                     max_completion_length=4, num_iterations=2, max_steps=4, report_to="none",
                     logging_steps=1, bf16=False, disable_tqdm=True, learning_rate=3e-3, seed=0, beta=0.0,
                     save_strategy="no")
    sched = Traced(window=1)
    t = GRPOBRTrainer(model=tiny_gpt2(tok, n_embd=16), reward_funcs=[grpo_reward(addition_reward)], args=cfg,
                      train_dataset=prompt_dataset(tok, 16).remove_columns(["input_ids"]), processing_class=tok,
                      epsilon=sched, token_level=True, entropy_normaliser=normaliser)
    t.train()
    first = sched.signals[0]
    if normaliser == "initial":
        assert [s.max_entropy for s in sched.signals] == [first.entropy] * len(sched.signals)
        assert t.normaliser.reference == first.entropy
    else:
        assert all(s.max_entropy == pytest.approx(math.log(32_016)) for s in sched.signals)
    assert len(sched.signals) == 2 and first.entropy > 5.0  # an untrained model: near uniform
