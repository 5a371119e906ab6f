"""What PPOBRTrainer's loop stands on beyond TRL 1.12: models, optimizer, data, logging and
checkpoints, on transformers' ``Trainer`` machinery and accelerate.

TRL 1.12's ``PPOTrainer.__init__`` set these up; TRL 1.13 deleted it. :class:`PPOBase` sets up
the same (same constructor arguments, same order of random draws, so that a run on it equals
the same run on TRL 1.12: ``tests/test_trl_ppo_base.py``) and nothing else: the iteration itself
is :class:`ppobr_trl.ppo.PPOBRLoop`'s, shared by both lines. It never calls ``Trainer.__init__``
(which would build a dataloader and a loop of its own); it borrows ``Trainer``'s optimizer and
scheduler factory, ``log``, callbacks and checkpoint writing.

LoRA: with ``peft_config`` (or a ``PeftModel`` policy) and no ``ref_model``, the reference
policy is the base model with the adapters disabled, so no second copy of the weights is held.
"""

from __future__ import annotations

import copy
import math
import os
from contextlib import contextmanager, nullcontext
from typing import Any

import torch
from accelerate import Accelerator
from torch.utils.data import DataLoader
from transformers import DataCollatorWithPadding, GenerationConfig, Trainer, TrainerControl
from transformers.integrations import get_reporting_integration_callbacks
from transformers.trainer import DEFAULT_CALLBACKS, DEFAULT_PROGRESS_CALLBACK
from transformers.trainer_callback import CallbackHandler, ExportableState, PrinterCallback

from ppobr_trl._ppo_parts import PolicyAndValue, PPOState, generate_with_logits, score_sequences, truncate_after_stop

__all__ = ["PPOBase", "disable_dropout"]


def disable_dropout(model: torch.nn.Module) -> None:
    """Dropout probability 0 everywhere: PPO's ratio must be 1 on the rollout's own parameters."""
    for module in model.modules():
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0


def _exact_div(a: int, b: int, what: str) -> int:
    if a % b:
        raise ValueError(f"{what}: {a} is not a multiple of num_mini_batches={b}; change "
                         "per_device_train_batch_size, gradient_accumulation_steps or num_mini_batches")
    return a // b


class PPOBase(Trainer):
    """Models, optimizer, accelerator, data and Trainer bookkeeping for an RLHF PPO loop.

    Arguments as TRL 1.12's ``PPOTrainer``: ``args`` (a :class:`ppobr_trl.PPOBRConfig`),
    ``processing_class`` (the tokenizer), ``model`` (the policy), ``ref_model`` (None: a frozen
    copy, or with PEFT the adapter-free base), ``reward_model`` and ``value_model`` (sequence
    models: a ``base_model_prefix`` backbone and a ``score`` head), ``train_dataset`` (tokenised
    prompts in ``input_ids``), ``data_collator``, ``eval_dataset``, ``optimizers``, ``callbacks``,
    ``peft_config``.
    """

    def __init__(self, args: Any, processing_class: Any, model: Any, ref_model: Any, reward_model: Any,
                 train_dataset: Any, value_model: Any, data_collator: Any = None, eval_dataset: Any = None,
                 optimizers: tuple[Any, Any] = (None, None), callbacks: list[Any] | None = None,
                 peft_config: Any = None) -> None:
        if train_dataset is None:
            raise ValueError("train_dataset is required")
        if ref_model is not None and ref_model is model:
            raise ValueError("model and ref_model are the same object: pass a copy, or ref_model=None "
                             "(a frozen copy is made; with PEFT the adapter-free base model is the reference)")
        self.args = args
        self.processing_class = processing_class
        self.data_collator = data_collator or DataCollatorWithPadding(processing_class)
        if args.stop_token == "eos":
            self.stop_token_id = processing_class.eos_token_id
        else:
            self.stop_token_id = args.stop_token_id  # None: responses run to response_length
        model.generation_config.eos_token_id = self.stop_token_id

        policy, self.is_peft_model = self._with_adapters(model, peft_config)
        self.policy_model = policy
        self.model_adapter_name = args.model_adapter_name
        self.ref_adapter_name = args.ref_adapter_name
        if ref_model is not None:
            self.ref_model = ref_model
        elif self.is_peft_model:
            self.ref_model = None  # the adapters disabled (null_ref_context): no second copy
        else:
            self.ref_model = copy.deepcopy(policy).eval().requires_grad_(False)
        self.reward_model = reward_model
        self.value_model = value_model
        self.train_dataset, self.eval_dataset = train_dataset, eval_dataset
        self.train_dataset_len = len(train_dataset)
        self.optimizer, self.lr_scheduler = optimizers
        self.optimizer_cls_and_kwargs = None

        # batch sizes: one rollout is local_batch_size prompts per process, split into
        # num_mini_batches optimizer steps of gradient_accumulation_steps micro-batches
        if args.total_episodes is None:
            args.total_episodes = int(args.num_train_epochs * self.train_dataset_len)
        self.accelerator = accelerator = Accelerator(gradient_accumulation_steps=args.gradient_accumulation_steps)
        args.world_size = accelerator.num_processes
        args.local_batch_size = args.per_device_train_batch_size * args.gradient_accumulation_steps
        args.micro_batch_size = int(args.per_device_train_batch_size * args.world_size)
        args.batch_size = int(args.local_batch_size * args.world_size)
        args.mini_batch_size = _exact_div(args.batch_size, args.num_mini_batches, "batch_size")
        args.local_mini_batch_size = _exact_div(args.local_batch_size, args.num_mini_batches, "local_batch_size")
        if args.whiten_rewards and args.local_mini_batch_size < 8:
            raise ValueError(f"whiten_rewards=True needs at least 8 prompts per process and minibatch "
                             f"(local_mini_batch_size is {args.local_mini_batch_size})")
        args.num_total_batches = math.ceil(args.total_episodes / args.batch_size)
        self.local_seed = args.seed + accelerator.process_index * 100003  # a prime: distinct per process
        if args.num_sample_generations > 0:
            self.sample_generations_freq = max(1, args.num_total_batches // args.num_sample_generations)

        for module in (policy, self.ref_model, value_model, reward_model):
            if module is not None:
                disable_dropout(module)
        self.model = PolicyAndValue(policy, value_model)
        self.model.config = policy.config
        # the LR schedule is stepped once per PPO iteration
        self.create_optimizer_and_scheduler(num_training_steps=args.num_total_batches)

        self.callbacks = DEFAULT_CALLBACKS + get_reporting_integration_callbacks(args.report_to) + list(callbacks or [])
        self.callback_handler = CallbackHandler(self.callbacks, self.model, processing_class, self.optimizer,
                                                self.lr_scheduler)
        self.add_callback(PrinterCallback if args.disable_tqdm else DEFAULT_PROGRESS_CALLBACK)
        self.control = TrainerControl()
        self.state = PPOState(
            is_local_process_zero=self.is_local_process_zero(), is_world_process_zero=self.is_world_process_zero(),
            stateful_callbacks=[cb for cb in self.callback_handler.callbacks + [self.control]
                                if isinstance(cb, ExportableState)])
        self.current_flos = 0
        self.hp_search_backend = None
        self.is_deepspeed_enabled = getattr(accelerator.state, "deepspeed_plugin", None) is not None
        self.is_fsdp_enabled = getattr(accelerator.state, "fsdp_plugin", None) is not None
        self.hub_model_id = None
        if args.push_to_hub:
            self.init_hf_repo()
        if args.should_save:
            os.makedirs(args.output_dir, exist_ok=True)

        self.dataloader = DataLoader(train_dataset, batch_size=args.local_batch_size, shuffle=True,
                                     collate_fn=self.data_collator, drop_last=True)  # drop_last: one shape
        # Every process shuffles the prompts alike (seeded before prepare), then samples with its own seed.
        torch.manual_seed(args.seed)
        self.model, self.optimizer, self.dataloader = accelerator.prepare(self.model, self.optimizer, self.dataloader)
        torch.manual_seed(self.local_seed)
        self.eval_dataloader = accelerator.prepare(DataLoader(
            eval_dataset, batch_size=args.per_device_eval_batch_size, collate_fn=self.data_collator,
            drop_last=True)) if eval_dataset is not None else None

        if self.ref_model is None and not self.is_peft_model:
            raise ValueError("no reference model: pass ref_model, or a PEFT policy (its base is the reference)")
        if self.is_deepspeed_enabled:
            from trl.models.utils import prepare_deepspeed  # TRL maintains it (GRPO's reference model)

            self.reward_model = prepare_deepspeed(self.reward_model, accelerator)
            if self.ref_model is not None:
                self.ref_model = prepare_deepspeed(self.ref_model, accelerator)
        else:
            if self.ref_model is not None:
                self.ref_model = self.ref_model.to(accelerator.device)
            self.reward_model = self.reward_model.to(accelerator.device)

    @staticmethod
    def _with_adapters(model: Any, peft_config: Any) -> tuple[Any, bool]:
        try:
            from peft import PeftModel, get_peft_model
        except ImportError:
            if peft_config is not None:
                raise ImportError("peft_config needs peft: pip install 'ppobr[lm]'") from None
            return model, False
        if peft_config is not None:
            if isinstance(model, PeftModel):
                raise ValueError("model is already a PeftModel and peft_config adds another adapter: merge "
                                 "and unload the first, or pass peft_config=None")
            model = get_peft_model(model, peft_config)
        return model, isinstance(model, PeftModel)

    # ------------------------------------------------------------------------------ Trainer hooks
    def get_train_dataloader(self) -> DataLoader:
        return self.dataloader

    def get_eval_dataloader(self, eval_dataset: Any = None) -> DataLoader | None:
        return self.eval_dataloader

    @contextmanager
    def null_ref_context(self):
        """The reference policy for PEFT: the base model with the adapters disabled (or the
        reference adapter, ``ref_adapter_name``)."""
        policy = self.accelerator.unwrap_model(self.model).policy
        with policy.disable_adapter() if self.is_peft_model and not self.ref_adapter_name else nullcontext():
            if self.ref_adapter_name:
                policy.set_adapter(self.ref_adapter_name)
            yield
            if self.ref_adapter_name:
                policy.set_adapter(self.model_adapter_name or "default")

    def save_model(self, output_dir: str | None = None, _internal_call: bool = False) -> None:
        """Save the policy alone (what inference needs); the critic goes beside it in checkpoints."""
        whole = self.model
        self.model = self.accelerator.unwrap_model(whole).policy
        if self.is_deepspeed_enabled:
            backup, self.deepspeed = getattr(self, "deepspeed", None), self.model
        try:
            super().save_model(output_dir, _internal_call)
        finally:
            self.model = whole
            if self.is_deepspeed_enabled:
                self.deepspeed = backup

    @torch.no_grad()
    def generate_completions(self, sampling: bool = False) -> None:
        """Print near-greedy completions of the eval set with their scores (the first batch
        only when ``sampling``); nothing without an eval set."""
        if self.eval_dataloader is None:
            return
        from trl.models.utils import unwrap_model_for_generation

        tok, pad = self.processing_class, self.processing_class.pad_token_id
        kwargs = {"max_new_tokens": self.args.response_length, "temperature": 0.01 + 1e-7, "top_k": 0.0,
                  "top_p": 1.0, "do_sample": True}
        rows = []
        with unwrap_model_for_generation(self.model, self.accelerator, generation_kwargs=kwargs,
                                         gather_deepspeed3_params=self.args.ds3_gather_for_generation) as unwrapped:
            for batch in self.eval_dataloader:
                query = batch["input_ids"]
                ctx = query.shape[1]
                query_response, _ = generate_with_logits(unwrapped.policy, query, query.shape[0], pad,
                                                         GenerationConfig(**kwargs))
                response = query_response[:, ctx:]
                if self.stop_token_id is not None:
                    response = truncate_after_stop(self.stop_token_id, pad, response)
                _, score, _ = score_sequences(self.reward_model, torch.cat((query, response), 1), pad, ctx)
                rows += zip(tok.batch_decode(query, skip_special_tokens=True), tok.batch_decode(response),
                            score.float().cpu().tolist())
                if sampling:
                    break
        if self.accelerator.is_main_process:
            for query, response, score in rows[:5]:
                self.accelerator.print(f"[{score:+.3f}] {query!r} -> {response!r}")
