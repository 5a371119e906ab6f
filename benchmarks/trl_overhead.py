"""Wall-clock cost of PPO-BR inside TRL: per PPO iteration and per GRPO step, vs the plain trainer.

    python -m benchmarks.trl_overhead --repeats 7 [--out benchmarks/results/integrations/trl_overhead]

Same tiny model (2-layer, 64-wide GPT-2 from a config, char tokenizer, short warm-up), same
seed, same data for every arm; arms are interleaved inside each repetition (in a rotating
order) so drift on a shared machine hits them alike. Time per iteration/step is taken from
``on_step_end`` timestamps of a TrainerCallback (first iteration dropped as warm-up), the
median within a run, then the median across repetitions. Arms:

* PPO (batch 4, 8 response tokens, 4 epochs x 2 minibatches): TRL ``PPOTrainer`` as shipped;
  the same with its two per-iteration ``gc.collect()`` calls skipped (on CPU they are most of
  its time, and our loop does not make them); ``PPOBRTrainer`` with a constant threshold (our
  update loop alone); with ``PPOBRSchedule``; with ``PPOBRSchedule`` per token.
* GRPO (batch 8 = 2 prompts x 4 generations, 8 tokens, ``num_iterations=2`` so clipping
  acts): TRL ``GRPOTrainer``; ``GRPOBRTrainer`` with ``PPOBRSchedule``; per token.

Prints the tables; ``--out PATH`` writes the record (``benchmarks.records``: one row per trainer,
arm and repetition) to PATH.json and the page to PATH.md (the committed one:
``benchmarks/results/integrations/trl_overhead.md``, written before the record format).
"""

from __future__ import annotations

import argparse
import copy
import gc
import random
import statistics
import tempfile
import time
from collections import defaultdict
from typing import Any

import numpy as np
import torch

from benchmarks.records import add_out_argument, make_record, write_record

OWN: dict[str, list[float]] = defaultdict(list)
"""Per run: seconds spent in PPO-BR's own code (trainer.ppobr_seconds) / run wall time."""


def _seed() -> None:
    np.random.seed(0)
    random.seed(0)
    torch.manual_seed(0)


def _timer() -> Any:
    from transformers import TrainerCallback

    class StepTimer(TrainerCallback):
        def __init__(self) -> None:
            self.stamps: list[float] = []

        def on_train_begin(self, args, state, control, **kw):  # noqa: ANN001
            self.stamps = [time.perf_counter()]

        def on_step_end(self, args, state, control, **kw):  # noqa: ANN001
            self.stamps.append(time.perf_counter())

        def per_step(self) -> float:
            d = np.diff(self.stamps)[1:]  # drop the first (warm-up) interval
            return float(np.median(d))

        def total(self) -> float:
            return self.stamps[-1] - self.stamps[0]

    return StepTimer()


def ppo_arm(kind: str, parts: tuple, iterations: int, out: str) -> float:
    from trl.experimental.ppo import PPOConfig, PPOTrainer

    from ppobr.schedules import ConstantSchedule, PPOBRSchedule
    from ppobr_trl import PPOBRTrainer, RewardFunctionModel
    from ppobr_trl.toy import addition_reward, tiny_value_model

    tok, base, ds = parts
    ds = ds.remove_columns(["prompt"])
    _seed()
    cfg = PPOConfig(output_dir=out, per_device_train_batch_size=4, gradient_accumulation_steps=1,
                    num_mini_batches=2, num_ppo_epochs=4, total_episodes=4 * iterations,
                    response_length=8, stop_token=None, report_to="none",
                    num_sample_generations=0, seed=0, save_strategy="no", logging_steps=1,
                    disable_tqdm=True, learning_rate=1e-4, bf16=False)
    timer = _timer()
    kw: dict[str, Any] = dict(args=cfg, processing_class=tok, model=copy.deepcopy(base),
                              ref_model=copy.deepcopy(base),
                              reward_model=RewardFunctionModel(addition_reward, tok, prompts=ds["input_ids"]),
                              train_dataset=ds, value_model=tiny_value_model(base), callbacks=[timer])
    if kind in ("trl", "trl_nogc"):
        trainer = PPOTrainer(**kw)
    elif kind == "constant":
        trainer = PPOBRTrainer(**kw, epsilon=ConstantSchedule(0.2))
    elif kind == "ppobr":
        trainer = PPOBRTrainer(**kw, epsilon=PPOBRSchedule())
    else:
        trainer = PPOBRTrainer(**kw, epsilon=PPOBRSchedule(), token_level=True)
    if kind == "trl_nogc":
        # TRL's loop calls gc.collect() twice per iteration (to release GPU memory); on CPU that
        # is most of its time. This arm is TRL's loop with those collections skipped.
        real = gc.collect
        gc.collect = lambda *a, **k: 0
        try:
            trainer.train()
        finally:
            gc.collect = real
    else:
        trainer.train()
    OWN[kind].append(getattr(trainer, "ppobr_seconds", 0.0) / timer.total())
    return timer.per_step()


def grpo_arm(kind: str, parts: tuple, steps: int, out: str) -> float:
    from trl import GRPOConfig, GRPOTrainer

    from ppobr.schedules import PPOBRSchedule
    from ppobr_trl import GRPOBRTrainer, grpo_reward
    from ppobr_trl.toy import addition_reward

    tok, base, ds = parts
    _seed()
    cfg = GRPOConfig(output_dir=out, per_device_train_batch_size=8, num_generations=4,
                     max_completion_length=8, num_iterations=2, max_steps=steps,
                     report_to="none", logging_steps=1, bf16=False, disable_tqdm=True,
                     learning_rate=1e-4, seed=0, beta=0.0, save_strategy="no")
    timer = _timer()
    kw: dict[str, Any] = dict(model=copy.deepcopy(base), reward_funcs=[grpo_reward(addition_reward)],
                              args=cfg, train_dataset=ds.remove_columns(["input_ids"]),
                              processing_class=tok, callbacks=[timer])
    if kind == "trl":
        trainer = GRPOTrainer(**kw)
    elif kind == "ppobr":
        trainer = GRPOBRTrainer(**kw, epsilon=PPOBRSchedule())
    else:
        trainer = GRPOBRTrainer(**kw, epsilon=PPOBRSchedule(), token_level=True)
    trainer.train()
    OWN["grpo_" + kind].append(getattr(trainer, "ppobr_seconds", 0.0) / timer.total())
    return timer.per_step()


def main(argv: list[str] | None = None) -> None:
    import transformers

    from ppobr_trl.toy import char_tokenizer, prompt_dataset, tiny_gpt2, warm_up

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--ppo-iterations", type=int, default=8)
    p.add_argument("--grpo-steps", type=int, default=40)
    p.add_argument("--threads", type=int, default=1)
    add_out_argument(p)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    transformers.logging.set_verbosity_error()

    tok = char_tokenizer()
    base = tiny_gpt2(tok, seed=0)
    warm_up(base, tok, steps=100)
    parts = (tok, base, prompt_dataset(tok, 64))
    ppo_kinds = ["trl", "trl_nogc", "constant", "ppobr", "token"]
    grpo_kinds = ["trl", "ppobr", "token"]
    ppo_t: dict[str, list[float]] = {k: [] for k in ppo_kinds}
    grpo_t: dict[str, list[float]] = {k: [] for k in grpo_kinds}
    with tempfile.TemporaryDirectory() as tmp:
        # One untimed pass of each trainer first: imports, allocator and kernel warm-up.
        ppo_arm("trl", parts, 2, tmp + "/w")
        grpo_arm("trl", parts, 4, tmp + "/w")
        for rep in range(args.repeats):
            for k in ppo_kinds[rep % 5:] + ppo_kinds[:rep % 5]:
                ppo_t[k].append(ppo_arm(k, parts, args.ppo_iterations, f"{tmp}/p{k}{rep}"))
            for k in grpo_kinds[rep % 3:] + grpo_kinds[:rep % 3]:
                grpo_t[k].append(grpo_arm(k, parts, args.grpo_steps, f"{tmp}/g{k}{rep}"))
            print(f"rep {rep}: PPO " + " ".join(f"{k} {ppo_t[k][-1] * 1e3:.1f}ms" for k in ppo_kinds)
                  + " | GRPO " + " ".join(f"{k} {grpo_t[k][-1] * 1e3:.1f}ms" for k in grpo_kinds),
                  flush=True)

    def rows(title: str, times: dict[str, list[float]], names: dict[str, str],
             refs: tuple[str, ...]) -> list[str]:
        head = " | ".join(f"vs {r} (paired median)" for r in refs)
        out = [f"| {title} | median s | IQR s | {head} |", "|---|---|---|" + "---|" * len(refs)]
        for k, name in names.items():
            t = times[k]
            q = np.percentile(t, [25, 75])
            rel = " | ".join(
                f"{(statistics.median(a / b for a, b in zip(t, times[r])) - 1) * 100:+.1f}%"
                for r in refs)
            out.append(f"| {name} ({k}) | {statistics.median(t):.4f} | {q[0]:.4f}–{q[1]:.4f} | {rel} |")
        return out

    lines = rows("PPO, per iteration", ppo_t, {
        "trl": "TRL PPOTrainer as shipped",
        "trl_nogc": "TRL PPOTrainer, its 2 gc.collect() per iteration skipped",
        "constant": "PPOBRTrainer, constant 0.2 (our loop, no PPO-BR)",
        "ppobr": "PPOBRTrainer, PPOBRSchedule", "token": "PPOBRTrainer, PPOBRSchedule per token"},
        ("trl", "trl_nogc", "constant"))
    lines += [""] + rows("GRPO, per step", grpo_t, {
        "trl": "TRL GRPOTrainer", "ppobr": "GRPOBRTrainer, PPOBRSchedule",
        "token": "GRPOBRTrainer, PPOBRSchedule per token"}, ("trl",))
    lines += ["", "Time inside PPO-BR's own code (entropy signal, schedule update, per-token "
              "thresholds; `trainer.ppobr_seconds`) as a share of the run's wall time, median over "
              "repetitions (direct accounting, free of machine noise):", "",
              "| arm | PPO-BR share of wall time |", "|---|---|"]
    for k in ("constant", "ppobr", "token", "grpo_ppobr", "grpo_token"):
        if OWN[k]:
            lines.append(f"| {k} | {statistics.median(OWN[k]) * 100:.2f}% |")
    text = "\n".join(lines)
    print(text)
    if not args.out:
        return
    rows_out = [{"trainer": trainer, "arm": k, "repeat": i, "seconds": v}
                for trainer, times in (("ppo", ppo_t), ("grpo", grpo_t)) for k, ts in times.items()
                for i, v in enumerate(ts)]
    record = make_record("trl_overhead", rows_out, ppobr_share={k: v for k, v in OWN.items() if v})
    write_record(args.out, record,
        "# PPO-BR overhead inside TRL\n\n"
        f"Command: `python -m benchmarks.trl_overhead --repeats {args.repeats} --ppo-iterations "
        f"{args.ppo_iterations} --grpo-steps {args.grpo_steps} --threads {args.threads}`. "
        "Tiny 2-layer 64-wide GPT-2, CPU, one thread; median over repetitions of the "
        "per-run median iteration time; 'paired' is the median over repetitions of "
        "(arm / TRL) within the same repetition.\n\n" + text + "\n")


if __name__ == "__main__":
    main()
