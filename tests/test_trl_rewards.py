"""The reward-function adapter: right scores through TRL's own reader, loud errors otherwise."""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("trl")

from trl.experimental.utils import get_reward  # noqa: E402

from ppobr_trl import RewardFunctionError, RewardFunctionModel, check_rewards, grpo_reward  # noqa: E402
from ppobr_trl.toy import addition_reward, char_tokenizer  # noqa: E402


@pytest.fixture(scope="module")
def tok():
    return char_tokenizer()


def batch(tok, texts, context_length):
    """prompt + response ids the way TRL's PPO builds them: left-padded prompts, right-padded responses."""
    rows = []
    for prompt, response in texts:
        p = tok(prompt, add_special_tokens=False)["input_ids"]
        r = tok(response, add_special_tokens=False)["input_ids"]
        rows.append(([tok.pad_token_id] * (context_length - len(p)) + p, r))
    width = max(len(r) for _, r in rows)
    return torch.tensor([p + r + [tok.pad_token_id] * (width - len(r)) for p, r in rows])


def test_scores_read_by_trl_get_reward_equal_the_function(tok):
    prompts = ["3+4=", "9+9=", "12+5="]
    rm = RewardFunctionModel(lambda ps, cs: [float(len(p) * 10 + len(c)) for p, c in zip(ps, cs)],
                             tok, prompts=prompts)
    ids = batch(tok, [("3+4=", "7"), ("9+9=", "18 "), ("12+5=", "")], context_length=5)
    _, scores, _ = get_reward(rm, ids, tok.pad_token_id, 5)
    assert scores.tolist() == [41.0, 43.0, 50.0]


def test_split_finds_the_longest_matching_prompt(tok):
    rm = RewardFunctionModel(addition_reward, tok, prompts=["1+1=", "1+1=1"])
    ids = batch(tok, [("1+1=1", "2")], context_length=5)
    prompts, completions = rm.split(ids, ids != tok.pad_token_id)
    assert prompts == ["1+1=1"] and completions == ["2"]


def test_unknown_prompt_is_an_error(tok):
    rm = RewardFunctionModel(addition_reward, tok, prompts=["1+1="])
    ids = batch(tok, [("2+2=", "4")], context_length=4)
    with pytest.raises(ValueError, match="none of the prompts"):
        rm(ids, ids != tok.pad_token_id)


@pytest.mark.parametrize("fn, exc, msg", [
    (lambda p, c: [0.0] * (len(c) - 1), ValueError, "returned 1 rewards for 2"),
    (lambda p, c: [float("nan")] * len(c), ValueError, "finite"),
    (lambda p, c: [math.inf] * len(c), ValueError, "finite"),
    (lambda p, c: ["1"] * len(c), TypeError, "real numbers"),
    (lambda p, c: None, TypeError, "list of 2 floats"),
])
def test_bad_reward_values_raise(tok, fn, exc, msg):
    rm = RewardFunctionModel(fn, tok, prompts=["1+1=", "2+2="])
    ids = batch(tok, [("1+1=", "2"), ("2+2=", "4")], context_length=4)
    with pytest.raises(exc, match=msg):
        rm(ids, ids != tok.pad_token_id)
    with pytest.raises(exc, match=msg):
        grpo_reward(fn)(["1+1=", "2+2="], ["2", "4"])


def test_a_raising_reward_function_is_reported_with_its_cause(tok):
    def broken(prompts, completions):
        raise KeyError("missing answer key")

    with pytest.raises(RewardFunctionError, match="broken raised KeyError") as info:
        grpo_reward(broken)(["1+1="], ["2"])
    assert isinstance(info.value.__cause__, KeyError)


def test_grpo_wrapper_passes_through_good_rewards_and_handles_messages():
    fn = grpo_reward(addition_reward)
    assert fn.__name__ == "addition_reward"
    assert fn(["3+4=", "3+4="], ["7", "8"]) == [1.0, 0.0]
    assert fn([[{"role": "user", "content": "3+4="}]], [[{"role": "assistant", "content": "7"}]]) == [1.0]


def test_constructor_checks(tok):
    with pytest.raises(TypeError, match="callable"):
        RewardFunctionModel("not a function", tok, prompts=["1+1="])
    with pytest.raises(ValueError, match="needs the prompts"):
        RewardFunctionModel(addition_reward, tok, prompts=[])
    assert check_rewards(torch.tensor([1.0, 2.0]), 2, addition_reward) == [1.0, 2.0]


def test_two_digit_task_gives_graded_credit():
    from ppobr_trl.toy import sum_prompts, sum_reward

    assert sum_prompts(1, seed=3)[0][0][2] == "+" and len(sum_prompts(1, seed=3)[0][1]) == 3
    prompts = ["07+38="] * 5
    assert sum_reward(prompts, ["045", "046", "145", "999", "04"]) == pytest.approx([1, 2 / 3, 2 / 3, 0, 2 / 3])


def test_sampled_score_is_reproducible_and_leaves_the_callers_rng_alone(tok):
    from ppobr_trl.toy import score, tiny_gpt2

    model = tiny_gpt2(tok, seed=0, suppress_eos=True)
    torch.manual_seed(5)
    state = torch.random.get_rng_state()
    a = score(model, tok, n=20, task="add2", temperature=1.0, samples=2)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert a == score(model, tok, n=20, task="add2", temperature=1.0, samples=2)
    with pytest.raises(ValueError, match="temperature=0"):
        score(model, tok, n=2, task="add2", temperature=0, samples=2)
    with pytest.raises(ValueError, match="task='add3'"):
        score(model, tok, n=2, task="add3")
