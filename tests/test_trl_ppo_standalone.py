"""StandalonePPOBRTrainer's own set-up (ppobr_trl.ppo_base), on every TRL line: what TRL 1.12's
PPOTrainer.__init__ did for it before TRL deleted it."""

from __future__ import annotations

import copy

import pytest
import torch

pytest.importorskip("trl")

from ppobr_trl import PPOBRConfig, RewardFunctionModel, StandalonePPOBRTrainer  # noqa: E402
from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2, tiny_value_model  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def parts():
    tok = char_tokenizer()
    return tok, tiny_gpt2(tok, seed=0), prompt_dataset(tok, 16).remove_columns(["prompt"])


def make(parts, tmp_path, *, ref="copy", eval_dataset=None, **config):
    tok, base, ds = parts
    cfg = PPOBRConfig(output_dir=str(tmp_path), **{
        "per_device_train_batch_size": 4, "num_mini_batches": 2, "num_ppo_epochs": 1, "total_episodes": 8,
        "response_length": 3, "report_to": "none", "num_sample_generations": 0, "seed": 0, "bf16": False,
        "disable_tqdm": True, "save_strategy": "no", **config})
    model = copy.deepcopy(base)
    ref_model = {"copy": copy.deepcopy(base), "none": None, "same": model}[ref]
    return StandalonePPOBRTrainer(
        args=cfg, processing_class=tok, model=model, ref_model=ref_model,
        reward_model=RewardFunctionModel(addition_reward, tok, prompts=ds["input_ids"]),
        value_model=tiny_value_model(base), train_dataset=ds, eval_dataset=eval_dataset, epsilon=0.2)


def test_derived_batch_sizes_and_a_frozen_reference_copy(parts, tmp_path):
    t = make(parts, tmp_path, ref="none", gradient_accumulation_steps=2)
    a = t.args
    assert (a.local_batch_size, a.batch_size, a.local_mini_batch_size, a.num_total_batches) == (8, 8, 4, 1)
    # no ref_model and no PEFT: a frozen copy, in eval mode, apart from the policy's storage
    assert t.ref_model is not None and not t.ref_model.training
    assert not any(p.requires_grad for p in t.ref_model.parameters())
    policy = t.accelerator.unwrap_model(t.model).policy
    assert all(p.data_ptr() != q.data_ptr() for p, q in zip(policy.parameters(), t.ref_model.parameters()))
    assert all(m.p == 0.0 for m in policy.modules() if isinstance(m, torch.nn.Dropout))


def test_set_up_errors_name_the_fix(parts, tmp_path):
    with pytest.raises(ValueError, match="same object"):
        make(parts, tmp_path, ref="same")
    with pytest.raises(ValueError, match="num_mini_batches=3"):
        make(parts, tmp_path, num_mini_batches=3)
    with pytest.raises(ValueError, match="whiten_rewards"):
        make(parts, tmp_path, whiten_rewards=True)


def test_sample_generations_print_eval_completions_with_scores(parts, tmp_path, capsys):
    tok, _, ds = parts
    t = make(parts, tmp_path, eval_dataset=ds.select(range(4)), num_sample_generations=1,
             per_device_eval_batch_size=4)
    t.train()
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")]
    assert len(lines) == 4 and all("->" in ln for ln in lines)
