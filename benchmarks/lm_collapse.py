"""Why PPO on SmolLM2 collapses at seed 3 (issue 50 item 2): the lm-pretrained PPO run, instrumented.

    python -m benchmarks.lm_collapse --seed 3 --stop-after 1 --out first.json          # the first update
    python -m benchmarks.lm_collapse --seed 3 --stop-after 8 --eval --out base.json    # short run + held-out
    python -m benchmarks.lm_collapse --seed 3 --stop-after 8 --eval --lr 5e-6 --out lr.json   # one change

The run is the suite's ``trl-ppo`` (or ``--method ppobr-ppo``) at ``benchmarks.lm_pretrained``'s
settings, built in the same order of random draws, so its first iterations are the suite run's;
``--stop-after N`` ends it after N of its 30 iterations (the learning-rate schedule still spans
30, as in the suite). Each change flag alters one thing: ``--lr``, ``--kl-coef``, ``--vf-coef``,
``--reward-scale`` (the score times a factor), ``--value-head zero`` (the critic's fresh head
starts at 0), ``--no-whiten`` (raw GAE advantages).

Per iteration it records the scores, the critic's values, the GAE advantages before whitening
and what they would be with the critic's values at 0 (the reward's own part), the correlation
of each response's mean whitened advantage with its score, the KL to the reference, two decoded
responses, and per optimizer step approx KL, clip fraction (low / high), value loss and the
mean ratio. ``--eval`` adds held-out greedy exact accuracy (64 prompts) at the end.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch


class _Stop(Exception):
    pass


def _stats(x: torch.Tensor) -> dict[str, float]:
    x = x.double().reshape(-1)
    return {"mean": float(x.mean()), "std": float(x.std()) if x.numel() > 1 else 0.0,
            "min": float(x.min()), "max": float(x.max())}


def _corr(a: list[float], b: list[float]) -> float | None:
    if len(a) < 2 or statistics.pstdev(a) == 0 or statistics.pstdev(b) == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def instrumented(base: type, stop_after: int, no_whiten: bool, records: list[dict[str, Any]]) -> type:
    """``base`` (PPOBRTrainer) recording each iteration's diagnostics into ``records``."""
    from ppobr.gae import compute_gae

    class Instrumented(base):  # type: ignore[misc,valid-type]
        def _advantages(self, r):  # noqa: ANN001, ANN202
            adv, ret, kl, non_score = super()._advantages(r)
            valid = ~r.padding_mask
            raw = (ret - r.values).masked_fill(r.padding_mask, 0)
            if no_whiten:
                adv = raw
            # the same GAE with the critic's values at 0: the part of the advantage that is reward
            rewards = non_score.clone()
            rows = torch.arange(rewards.size(0))
            end = torch.where(r.sequence_lengths + 1 < rewards.size(1), r.sequence_lengths + 1, r.sequence_lengths)
            rewards[rows, end] += r.scores
            zeros = torch.zeros_like(rewards.T)
            term = torch.zeros_like(zeros, dtype=torch.bool)
            term[-1] = True
            adv0, _ = compute_gae(rewards.T, zeros, zeros, term, torch.zeros_like(term), self.args.gamma,
                                  self.args.lam)
            per_seq = [float(adv[i][valid[i]].mean()) for i in range(adv.size(0))]
            scores = r.scores.float().tolist()
            self._rec = {
                "iteration": self.ppobr_iteration + 1, "scores": scores,
                "values": _stats(r.values[~r.padding_mask_p1]),
                "advantage_raw": _stats(raw[valid]), "advantage_reward_only": _stats(adv0.T[valid]),
                "advantage_whitened": _stats(adv[valid]),
                "corr_seq_advantage_score": _corr(per_seq, scores),
                "kl_sum_mean": float(kl.sum(1).mean()), "tokens": int(valid.sum()),
                "responses": self.processing_class.batch_decode(r.responses[:2], skip_special_tokens=True),
                "steps": []}
            return adv, ret, kl, non_score

        def _micro_batch_loss(self, r, advantages, returns, epsilon, idx):  # noqa: ANN001, ANN202
            loss, terms = super()._micro_batch_loss(r, advantages, returns, epsilon, idx)
            self._rec["steps"].append({k: float(v) for k, v in terms.items()
                                       if k in ("approxkl", "pg_clipfrac", "clip_fraction_low", "clip_fraction_high",
                                                "vf_loss", "pg_loss", "ratio")})
            return loss, terms

        def _log_iteration(self, r, stats, epsilon, kl, non_score):  # noqa: ANN001, ANN202
            super()._log_iteration(r, stats, epsilon, kl, non_score)
            self._rec["epsilon"] = float(epsilon[0]) if not isinstance(epsilon[0], torch.Tensor) else None
            self._rec["lr_after"] = self.lr_scheduler.get_last_lr()[0]
            records.append(self._rec)
            print(json.dumps({k: v for k, v in self._rec.items() if k != "steps"} |
                             {"approxkl": [round(s["approxkl"], 4) for s in self._rec["steps"]],
                              "clipfrac": [round(s["pg_clipfrac"], 4) for s in self._rec["steps"]]}),
                  flush=True)
            if self.ppobr_iteration + 1 >= stop_after:
                raise _Stop

    return Instrumented


def run(seed: int, method: str, stop_after: int, lr: float, kl_coef: float, vf_coef: float,
        reward_scale: float, value_head: str, no_whiten: bool, evaluate: bool) -> dict[str, Any]:
    import transformers
    from trl.experimental.ppo import PPOConfig

    import ppobr_trl
    from benchmarks import lm_pretrained as lp
    from benchmarks.lm_task import method_schedule
    from ppobr_trl import RewardFunctionModel, load_pretrained
    from ppobr_trl.chat_arith import correct_reward, format_reward, ppo_dataset, problems
    from ppobr_trl.pretrained import value_model_for

    iterations = 30
    torch.set_num_threads(1)
    transformers.logging.set_verbosity_error()
    # the suite's order of draws (benchmarks.lm_pretrained.run; its held-out evaluation restores the RNG)
    transformers.set_seed(seed)
    np.random.seed(seed)
    model, tok = load_pretrained(lp.MODEL)
    test = problems(lp.HELD_OUT, seed=1000 + seed, split="held_out", low=lp.LOW, high=lp.HIGH)
    pool = 4 * ((lp.HIGH - lp.LOW + 1) ** 2) // 5
    train = problems(min(pool, iterations * lp.PPO_PROMPTS), seed=seed, split="train", low=lp.LOW, high=lp.HIGH)
    schedule, token_level = method_schedule(method)
    tok.padding_side = "left"
    ds = ppo_dataset(tok, train)

    def reward(prompts: list[str], completions: list[str]) -> list[float]:
        return [reward_scale * (c + lp.FORMAT_WEIGHT * f) for c, f in zip(correct_reward(prompts, completions),
                                                                         format_reward(prompts, completions))]

    records: list[dict[str, Any]] = []
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = PPOConfig(
            output_dir=tmp, per_device_train_batch_size=lp.PPO_PROMPTS, num_mini_batches=2, num_ppo_epochs=2,
            total_episodes=lp.PPO_PROMPTS * iterations, response_length=lp.MAX_TOKENS, stop_token="eos",
            temperature=lp.TEMPERATURE, learning_rate=lr, kl_coef=kl_coef, vf_coef=vf_coef, report_to="none",
            num_sample_generations=0, save_strategy="no", logging_steps=1, bf16=False, seed=seed,
            disable_tqdm=True, local_rollout_forward_batch_size=lp.PPO_PROMPTS)
        value = value_model_for(model, head="zero" if value_head == "zero" else "random")
        cls = instrumented(ppobr_trl.PPOBRTrainer, stop_after, no_whiten, records)
        trainer = cls(args=cfg, processing_class=tok, model=model, ref_model=copy.deepcopy(model),
                      reward_model=RewardFunctionModel(reward, tok, prompts=ds["input_ids"]), value_model=value,
                      train_dataset=ds, epsilon=schedule, token_level=token_level)
        trainer.remove_callback(transformers.PrinterCallback)
        try:
            trainer.train()
        except _Stop:
            pass
        out: dict[str, Any] = {"seed": seed, "method": method, "stop_after": stop_after, "lr": lr,
                               "kl_coef": kl_coef, "vf_coef": vf_coef, "reward_scale": reward_scale,
                               "value_head": value_head, "whiten": not no_whiten,
                               "train_wall_s": time.time() - t0, "iterations": records}
        if evaluate:
            from ppobr_trl.chat_arith import evaluate as ev

            policy = trainer.accelerator.unwrap_model(trainer.model).policy
            g = ev(policy, tok, test, max_new_tokens=lp.MAX_TOKENS, answers=4)
            out["held_out_greedy"] = g["exact"]
            out["held_out_forms"] = g["forms"]
            out["held_out_answers"] = g["answers"]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.lm_collapse", description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--method", default="trl-ppo", choices=("trl-ppo", "ppobr-ppo"))
    p.add_argument("--stop-after", type=int, default=1)
    p.add_argument("--lr", type=float, default=1e-5)
    p.add_argument("--kl-coef", type=float, default=0.02)
    p.add_argument("--vf-coef", type=float, default=0.1)
    p.add_argument("--reward-scale", type=float, default=1.0)
    p.add_argument("--value-head", choices=("fresh", "zero"), default="fresh",
                   help="fresh: the value head's random init (the suite's runs up to issue 50); zero: V = 0 at start")
    p.add_argument("--no-whiten", action="store_true")
    p.add_argument("--eval", action="store_true")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    if not 1 <= a.stop_after <= 30:
        print(f"error: --stop-after={a.stop_after} must be in 1..30", file=sys.stderr)
        return 2
    res = run(a.seed, a.method, a.stop_after, a.lr, a.kl_coef, a.vf_coef, a.reward_scale, a.value_head,
              a.no_whiten, a.eval)
    res["command"] = "python -m benchmarks.lm_collapse " + " ".join(sys.argv[1:] if argv is None else argv)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1) + "\n")
    if "held_out_greedy" in res:
        print(f"held-out greedy {res['held_out_greedy']:.3f}; forms {res['held_out_forms']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
