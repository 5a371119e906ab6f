"""The critic PPOBRTrainer's pretrained-model callers build (``value_model_for``): its value head
starts at 0 by default (issue 50 item 2: a random head's noise steered PPO's first update into a
collapse at seed 3 of lm-pretrained), and the random init draws the same random numbers."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("transformers")

from ppobr_trl.pretrained import VALUE_HEADS, value_model_for  # noqa: E402
from ppobr_trl.toy import char_tokenizer  # noqa: E402

torch.set_num_threads(1)


def _policy():
    from transformers import LlamaConfig, LlamaForCausalLM

    tok = char_tokenizer()
    torch.manual_seed(0)
    cfg = LlamaConfig(vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                      num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=64,
                      pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id,
                      bos_token_id=tok.bos_token_id, tie_word_embeddings=True)
    return LlamaForCausalLM(cfg), tok


def _values(critic, ids):
    backbone = getattr(critic, critic.base_model_prefix)
    hidden = backbone(input_ids=ids, output_hidden_states=True).hidden_states[-1]
    return critic.score(hidden).squeeze(-1)


def test_the_default_critic_starts_at_zero_and_its_head_learns():
    policy, tok = _policy()
    critic = value_model_for(policy)
    ids = torch.tensor([tok.encode("12+7=19")])
    values = _values(critic, ids)
    assert torch.count_nonzero(values) == 0
    # the backbone is the policy's own
    for (name, a), b in zip(getattr(critic, critic.base_model_prefix).state_dict().items(),
                            getattr(policy, policy.base_model_prefix).state_dict().values()):
        assert torch.equal(a, b), name
    # a value loss moves the head (its gradient is hidden state x error, not 0)
    ((values - 1.0) ** 2).mean().backward()
    assert critic.score.weight.grad is not None and critic.score.weight.grad.abs().sum() > 0


def test_the_random_head_is_kept_and_draws_the_same_random_numbers():
    policy, tok = _policy()
    ids = torch.tensor([tok.encode("12+7=19")])
    torch.manual_seed(5)
    random_head = value_model_for(policy, head="random")
    after_random = torch.rand(3)
    torch.manual_seed(5)
    zero_head = value_model_for(policy, head="zero")
    after_zero = torch.rand(3)
    assert torch.equal(after_random, after_zero)  # zeroing draws nothing: later draws are unchanged
    assert torch.count_nonzero(_values(random_head, ids)) == ids.numel()
    assert torch.count_nonzero(zero_head.score.weight) == 0
    assert set(VALUE_HEADS) == {"zero", "random"}


def test_an_unknown_head_is_one_clear_error():
    policy, _ = _policy()
    with pytest.raises(ValueError, match="head='gaussian'"):
        value_model_for(policy, head="gaussian")
