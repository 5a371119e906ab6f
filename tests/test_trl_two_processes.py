"""GRPO-BR and PPO-BR on two processes (torch.distributed with gloo, on the CPU): both ranks
clip with the same thresholds at every step (issue 50, item 5). The schedule has one writer,
the main process, whose state is broadcast (``ppobr_trl._common.one_writer_update``); a
schedule that would answer differently on each rank shows it.

This file is also the worker: ``python -m torch.distributed.run --nproc_per_node 2 THIS OUT``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from ppobr.schedules import PPOBRSchedule


class RankSkewedSchedule(PPOBRSchedule):
    """PPO-BR, but each rank's own answer is off by 0.001 x its rank: without one writer the
    ranks would clip differently."""

    def update(self, signals):
        self._value = super().update(signals) + 1e-3 * int(os.environ.get("RANK", "0"))
        return self._value


# ---------------------------------------------------------------------------------- the worker
def _grpo(out: str, schedule) -> list:
    from trl import GRPOConfig

    from ppobr_trl import GRPOBRTrainer, grpo_reward
    from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2

    used = []

    class Traced(GRPOBRTrainer):
        def _compute_loss(self, model, inputs):
            used.append([int(self.state.global_step), float(self.epsilon_low), float(self.epsilon_high),
                         float(self.schedule.value)])
            return super()._compute_loss(model, inputs)

    tok = char_tokenizer()
    cfg = GRPOConfig(output_dir=f"{out}/grpo", per_device_train_batch_size=4, num_generations=4,
                     max_completion_length=4, num_iterations=2, max_steps=6, report_to="none", logging_steps=1,
                     bf16=False, disable_tqdm=True, learning_rate=3e-3, seed=0, beta=0.0, loss_type="grpo",
                     epsilon_high=0.28, disable_dropout=True, save_strategy="no", use_cpu=True)
    trainer = Traced(model=tiny_gpt2(tok, seed=0), reward_funcs=[grpo_reward(addition_reward)], args=cfg,
                     train_dataset=prompt_dataset(tok, 32).remove_columns(["input_ids"]), processing_class=tok,
                     epsilon=schedule)
    trainer.train()
    return used + [trainer.schedule.state_dict()]


def _ppo(out: str, schedule) -> list:
    import copy

    from ppobr_trl import PPOBRConfig, PPOBRTrainer, RewardFunctionModel
    from ppobr_trl.toy import addition_reward, char_tokenizer, prompt_dataset, tiny_gpt2, tiny_value_model

    used = []

    class Traced(PPOBRTrainer):
        def _micro_batch_loss(self, r, advantages, returns, epsilon, idx):
            used.append([float(e) if e is not None else None for e in epsilon] + [float(self.schedule.value)])
            return super()._micro_batch_loss(r, advantages, returns, epsilon, idx)

    tok = char_tokenizer()
    base = tiny_gpt2(tok, seed=0)
    ds = prompt_dataset(tok, 32).remove_columns(["prompt"])
    cfg = PPOBRConfig(output_dir=f"{out}/ppo", per_device_train_batch_size=4, num_mini_batches=2, num_ppo_epochs=2,
                      total_episodes=24, response_length=4, stop_token="eos", report_to="none",
                      num_sample_generations=0, seed=0, logging_steps=1, disable_tqdm=True, learning_rate=3e-3,
                      bf16=False, save_strategy="no", use_cpu=True)
    trainer = Traced(args=cfg, processing_class=tok, model=copy.deepcopy(base), ref_model=copy.deepcopy(base),
                     reward_model=RewardFunctionModel(addition_reward, tok, prompts=ds["input_ids"]),
                     train_dataset=ds, value_model=tiny_value_model(base), epsilon=schedule)
    trainer.train()
    return used + [trainer.schedule.state_dict()]


def _worker(out: str) -> None:
    import torch

    torch.set_num_threads(1)
    rank = int(os.environ["RANK"])
    runs = {"grpo": _grpo(out, PPOBRSchedule(window=1)), "grpo_skewed": _grpo(out, RankSkewedSchedule(window=1)),
            "ppo": _ppo(out, PPOBRSchedule(window=1)), "ppo_skewed": _ppo(out, RankSkewedSchedule(window=1))}
    Path(out, f"rank{rank}.json").write_text(json.dumps(runs))


# ---------------------------------------------------------------------------------- the test
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_both_ranks_clip_with_the_same_thresholds_at_every_step(tmp_path):
    pytest.importorskip("trl")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TRL_EXPERIMENTAL_SILENCE": "1", "CUDA_VISIBLE_DEVICES": ""}
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                          "--master_addr", "127.0.0.1", "--master_port", str(_free_port()), __file__, str(tmp_path)],
                         capture_output=True, text=True, timeout=600, env=env, cwd=Path(__file__).parents[1])
    assert res.returncode == 0, res.stderr[-4000:]
    r0, r1 = (json.loads((tmp_path / f"rank{i}.json").read_text()) for i in (0, 1))
    for name in r0:
        steps0, state0 = r0[name][:-1], r0[name][-1]
        steps1, state1 = r1[name][:-1], r1[name][-1]
        assert len(steps0) == len(steps1) > 4, name
        assert steps0 == steps1, f"{name}: the ranks clipped differently"
        assert state0 == state1, f"{name}: the schedules' states differ"
        thresholds = {tuple(s[-3:]) for s in steps0}
        assert len(thresholds) > 1, f"{name}: the threshold never moved; equality would prove little"
    # the skewed schedule's main process answers without skew: every rank took rank 0's answer
    assert r1["grpo_skewed"][:-1] == r0["grpo"][:-1] and r1["ppo_skewed"][:-1] == r0["ppo"][:-1]


if __name__ == "__main__":
    _worker(sys.argv[1])
