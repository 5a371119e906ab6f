"""PPOBRTrainer with LoRA: the reference policy is the base model with the adapters disabled, so
no second copy of the weights is held (issue 50, item 1). On every TRL line, both classes."""

from __future__ import annotations

import copy
import random

import numpy as np
import pytest
import torch

pytest.importorskip("trl")
pytest.importorskip("peft")

from peft import LoraConfig  # noqa: E402

from ppobr_trl import PPOBRConfig, PPOBRTrainer, RewardFunctionModel, StandalonePPOBRTrainer  # noqa: E402
from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2, tiny_value_model  # noqa: E402

torch.set_num_threads(1)


def make(cls, tmp_path, lora: bool):
    tok = char_tokenizer()
    base = tiny_gpt2(tok, seed=0, n_layer=2, n_embd=128)
    ds = prompt_dataset(tok, 16).remove_columns(["prompt"])
    np.random.seed(0)
    random.seed(0)
    torch.manual_seed(0)
    cfg = PPOBRConfig(output_dir=str(tmp_path), per_device_train_batch_size=4, num_mini_batches=2,
                      num_ppo_epochs=1, total_episodes=8, response_length=3, report_to="none",
                      num_sample_generations=0, seed=0, learning_rate=1e-2, bf16=False, disable_tqdm=True,
                      save_strategy="no")
    peft = LoraConfig(r=4, lora_alpha=8, target_modules=["c_attn"], lora_dropout=0.0, task_type="CAUSAL_LM")
    trainer = cls(args=cfg, processing_class=tok, model=copy.deepcopy(base),
                  ref_model=None if lora else copy.deepcopy(base),
                  reward_model=RewardFunctionModel(addition_reward, tok, prompts=ds["input_ids"]),
                  value_model=tiny_value_model(base), train_dataset=ds, epsilon=0.2,
                  peft_config=peft if lora else None)
    return trainer, base, tok


def held_bytes(*modules) -> int:
    """Bytes of every distinct tensor storage the modules hold (shared storage counted once)."""
    storages = {}
    for m in modules:
        if m is None:
            continue
        for t in [*m.parameters(), *m.buffers()]:
            s = t.untyped_storage()
            storages[s.data_ptr()] = s.nbytes()
    return sum(storages.values())


@pytest.mark.parametrize("cls", sorted({PPOBRTrainer, StandalonePPOBRTrainer}, key=lambda c: c.__name__))
def test_lora_reference_is_the_base_without_a_copy(tmp_path, cls):
    full, base, tok = make(cls, tmp_path / "full", lora=False)
    lora, _, _ = make(cls, tmp_path / "lora", lora=True)
    assert lora.ref_model is None and lora.is_peft_model
    policy_bytes = held_bytes(base)
    adapters = sum(p.numel() * p.element_size() for n, p in lora.model.named_parameters() if "lora_" in n)
    assert 0 < adapters < 0.1 * policy_bytes
    # the full fine-tune holds the policy twice (the reference is a copy); LoRA once, plus adapters
    saved = held_bytes(full.model, full.ref_model) - held_bytes(lora.model, lora.ref_model)
    assert saved == policy_bytes - adapters

    lora.train()
    policy = lora.accelerator.unwrap_model(lora.model).policy
    trained = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert trained and all("lora_" in n for n in trained)  # only the adapters train
    ids = torch.tensor([tok("12+34=")["input_ids"]])
    with torch.no_grad():
        with lora.null_ref_context():
            ref = policy(input_ids=ids).logits
        moved = policy(input_ids=ids).logits
        original = base.eval()(input_ids=ids).logits
    torch.testing.assert_close(ref, original, rtol=0, atol=1e-6)  # adapters off: the base itself
    assert float((moved - original).abs().max()) > 1e-4  # and the adapters did train
