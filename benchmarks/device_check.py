"""The device check: what ``--device DEV`` does to speed and results, in one short script.

    python -m benchmarks.device_check --device cuda          # at most ~8 minutes on one H100
    python -m benchmarks.device_check --device cpu --quick   # a few minutes on a CPU (CI runs it)

Measured, each in the process that runs this script (steps/s are aggregate over a population):

* Hopper-v5 with CleanRL's MuJoCo settings: one run, and populations of 8 and 32 (``--quick``:
  one run and a population of 4, fewer steps);
* ALE/Pong-v5 (Nature CNN, 8 envs): 100k agent steps with the built-in vector env and with
  envpool, where envpool is installed (``--quick``: 4k steps, built-in only);
* CartPole-v1 to 500: the classic preset until the mean of the last 100 episodes reaches 475,
  or 500k steps (``--quick``: 50k steps, the return reached is reported);
* ``--compile`` against eager: Hopper-v5 seconds per iteration once compiled, one run and a
  population of 8 (``--quick``: 4), what compiling costs and after how many iterations it is
  repaid;
* results on DEV against the CPU: the first iterations of a fixed-seed CartPole run and a Hopper
  run on both, which must agree to float rounding (the update's arithmetic is the same; the
  order of reductions differs between devices);
* verl, where it is installed (``bash .ci/verl`` builds its environment; run there with
  ``--only verl``): one actor update of verl's, measured in response tokens/s, with the registered
  ``ppobr`` policy loss against verl's ``vanilla`` on the same batch, on a model of
  SmolLM2-135M's shape built from its config (``--quick``: a tiny one). What is measured is the
  update the actor workers run (log-probs, entropy, the policy loss through verl's own
  aggregation, backward, AdamW) and the hook's step; verl's Ray driver and its vLLM rollouts are
  not part of it.

It prints a table; with ``--out PATH`` (``--out auto``: ``benchmarks/results/device/<device-name>``)
it writes the record too (``benchmarks.records``: PATH.json, one row per figure of the table, every
measurement under ``results``; the table in PATH.md). Without ``--out`` it writes nothing, so
running it leaves a checkout clean. A figure it cannot measure (no envpool, no ALE ROMs) says why in its row.
"""

from __future__ import annotations

import argparse
import math
import platform
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.records import add_out_argument, make_record, write_record
from benchmarks.runner import cpu_model
from ppobr.devices import resolve_device
from ppobr.versions import package_versions

ROOT = Path(__file__).resolve().parent / "results" / "device"
HOPPER = dict(env="Hopper-v5", num_envs=1, num_steps=2048, update_epochs=10, num_minibatches=32,
              learning_rate=3e-4, ent_coef=0.0)


def _quiet(tmp: str, name: str, **kw: Any):
    from ppobr.ppo import PPOConfig

    return PPOConfig(progress=False, tensorboard=False, checkpoint_every=10_000, run_dir=f"{tmp}/{name}", **kw)


def hopper(device: str, members: int, steps: int) -> dict[str, Any]:
    """Aggregate training steps/s of ``members`` Hopper-v5 runs (one: a single run)."""
    from ppobr.ppo import PPOPopulation, PPOTrainer

    with tempfile.TemporaryDirectory() as tmp:
        cfgs = [_quiet(tmp, f"s{k}", seed=k, total_timesteps=steps, device=device, **HOPPER) for k in range(members)]
        runner = PPOTrainer(cfgs[0]) if members == 1 else PPOPopulation(cfgs)
        t0 = time.perf_counter()
        rows = runner.train()
        dt = time.perf_counter() - t0
        runner.close()
    return {"steps_per_s": members * steps / dt, "seconds": dt, "runs": members, "steps_per_run": steps,
            "iterations": len(rows) if members == 1 else len(rows[0])}


def pong(device: str, steps: int, vector_env: str) -> dict[str, Any]:
    from ppobr.ppo import PPOTrainer

    try:
        with tempfile.TemporaryDirectory() as tmp:
            tr = PPOTrainer(_quiet(tmp, "pong", env="ALE/Pong-v5", total_timesteps=steps, num_envs=8, num_steps=128,
                                   device=device, vector_env=vector_env))
            t0 = time.perf_counter()
            tr.train()
            dt = time.perf_counter() - t0
            tr.close()
    except (ImportError, ValueError) as exc:  # no envpool, or no ALE: say so in the row
        return {"skipped": str(exc).splitlines()[0][:200]}
    return {"steps_per_s": steps / dt, "seconds": dt, "steps": steps,
            "hours_for_10M": 10_000_000 / (steps / dt) / 3600}


def cartpole_to_500(device: str, budget: int) -> dict[str, Any]:
    from ppobr.ppo import PPOTrainer

    with tempfile.TemporaryDirectory() as tmp:
        tr = PPOTrainer(_quiet(tmp, "cp", env="CartPole-v1", total_timesteps=budget, seed=1, device=device))
        t0, best, at = time.perf_counter(), -math.inf, None
        while tr.iteration < tr.cfg.num_iterations:
            row = tr.train(max_iterations=1)[-1]
            r = row.get("episode_return_last100")
            if r is not None:
                best = max(best, r)
                if r >= 475 and at is None:
                    at = tr.global_step
                    break
        dt = time.perf_counter() - t0
        tr.close()
    return {"reached_475_at": at, "best_last100": best, "seconds": dt, "budget": budget}


def agreement(device: str, iterations: int) -> dict[str, Any]:
    """The first ``iterations`` metrics rows of fixed-seed runs on ``device`` and on the CPU."""
    from ppobr.ppo import PPOTrainer

    out = {}
    for name, kw in (("CartPole-v1", dict(env="CartPole-v1", total_timesteps=iterations * 512)),
                     ("Hopper-v5", dict(HOPPER, total_timesteps=iterations * 2048))):
        rows = []
        for dev in ("cpu", device):  # two runs even when DEV is the CPU: then they must be identical
            with tempfile.TemporaryDirectory() as tmp:
                tr = PPOTrainer(_quiet(tmp, "a", seed=3, device=dev, **kw))
                rows.append(tr.train())
                tr.close()
        keys = ("policy_loss", "value_loss", "approx_kl", "clip_fraction", "epsilon", "entropy")
        worst = 0.0
        for a, b in zip(*rows):
            for k in keys:
                if a.get(k) is not None and b.get(k) is not None:
                    worst = max(worst, abs(a[k] - b[k]) / max(abs(a[k]), 1e-8))
        timing = ("time_s", "steps_per_second", "schedule_time_s")
        same = [{k: v for k, v in r.items() if k not in timing} for r in rows[0]] == \
            [{k: v for k, v in r.items() if k not in timing} for r in rows[1]]
        out[name] = {"iterations": len(rows[0]), "max_relative_difference": worst,
                     "agree": worst < 1e-3, "identical": same}
    return out


def _iteration_seconds(runner, iterations: int) -> tuple[list[float], list[dict[str, Any]]]:
    times, rows = [], []
    for _ in range(iterations):
        t0 = time.perf_counter()
        got = runner.train(max_iterations=1)
        times.append(time.perf_counter() - t0)
        rows.append(got[-1] if got and isinstance(got[-1], dict) else got[0][-1])
    return times, rows


def update_alone(device: str, members: int, compile: bool, repeats: int = 3) -> float:
    """Seconds of one Hopper-shaped update (2048 samples, 10 epochs x 32 minibatches) of a
    ``members``-run stacked learner on a fixed synthetic batch: the part --compile changes,
    without the rollout's env noise. The median of ``repeats`` after a first (compiling) call."""
    import gymnasium as gym
    import torch

    from ppobr.engine import LossSettings, update_members
    from ppobr.learners import StackedLearner
    from ppobr.objectives import make_objective
    from ppobr.ppo.networks import MLPActorCritic

    torch.manual_seed(0)
    nets = [MLPActorCritic(11, gym.spaces.Box(-1, 1, (3,)), (64, 64)) for _ in range(members)]
    learner = StackedLearner(nets, 3e-4, device=device, compile=compile)
    n = 2048
    batch = {"obs": torch.randn(members, n, 11), "act": torch.randn(members, n, 3), "logp": torch.randn(members, n) - 3,
             "adv": torch.randn(members, n), "ret": torch.randn(members, n), "value": torch.randn(members, n)}
    batch = {k: v.to(device) for k, v in batch.items()}
    settings = LossSettings(update_epochs=10, minibatch_size=64, norm_adv=True, ent_coef=0.0, vf_coef=0.5,
                            max_grad_norm=0.5, value_clip=0.2, target_kl=None)
    perms = [lambda m, k=k: torch.randperm(m, generator=torch.Generator().manual_seed(k)) for k in range(members)]
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        update_members(batch, learner, objective=make_objective("clip"), coef=torch.full((members,), 0.2),
                       settings=settings, permutations=perms)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def compile_gain(device: str, members: int, iterations: int) -> dict[str, Any]:
    """``--compile`` against eager on Hopper-v5 (one run, or a population): seconds per iteration
    once compiled (the median of the iterations after the first two), what the first two cost
    beyond that (the compilation), and how far the first iteration's losses moved (float rounding)."""
    from ppobr.ppo import PPOPopulation, PPOTrainer

    out: dict[str, Any] = {"runs": members, "iterations": iterations}
    firsts = {}
    for mode in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            cfgs = [_quiet(tmp, f"s{k}", seed=k, total_timesteps=iterations * 2048, device=device, compile=mode,
                           **HOPPER) for k in range(members)]
            runner = PPOTrainer(cfgs[0]) if members == 1 else PPOPopulation(cfgs)
            times, rows = _iteration_seconds(runner, iterations)
            runner.close()
        steady = float(np.median(times[2:]))
        key = "compiled" if mode else "eager"
        out[key] = {"steady_s_per_iteration": steady, "first_two_extra_s": sum(times[:2]) - 2 * steady,
                    "seconds": times}
        firsts[key] = rows[0]
    out["speedup"] = out["eager"]["steady_s_per_iteration"] / out["compiled"]["steady_s_per_iteration"]
    out["update_alone_s"] = {"eager": update_alone(device, members, False),
                             "compiled": update_alone(device, members, True)}
    out["update_alone_speedup"] = out["update_alone_s"]["eager"] / out["update_alone_s"]["compiled"]
    saved = out["eager"]["steady_s_per_iteration"] - out["compiled"]["steady_s_per_iteration"]
    cost = out["compiled"]["first_two_extra_s"] - out["eager"]["first_two_extra_s"]
    out["break_even_iterations"] = cost / saved if saved > 0 else None
    out["first_iteration_max_relative_difference"] = max(
        abs(firsts["eager"][k] - firsts["compiled"][k]) / max(abs(firsts["eager"][k]), 1e-8)
        for k in ("policy_loss", "value_loss", "approx_kl", "entropy"))
    return out


def verl_step(device: str, quick: bool, repeats: int = 5) -> dict[str, Any]:
    """Response tokens/s of one actor update through verl's policy-loss registry: ``ppobr``
    (PPO-BR's thresholds, from :class:`ppobr_verl.PPOBRHook`) against ``vanilla`` at 0.2."""
    try:
        from verl.trainer.ppo.core_algos import get_policy_loss_fn
        from verl.workers.config.actor import ActorConfig

        import ppobr_verl
    except ImportError as err:  # the main environment: verl pins an older transformers
        return {"skipped": f"verl is not installed here ({err.name or err}); `bash .ci/verl` builds its environment"}
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    from ppobr.functional import categorical_log_prob_entropy
    from ppobr.schedules import PPOBRSchedule

    shape = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                 num_key_value_heads=2, vocab_size=512) if quick else \
        dict(hidden_size=576, intermediate_size=1536, num_hidden_layers=30, num_attention_heads=9,
             num_key_value_heads=3, vocab_size=49_152)  # SmolLM2-135M's shape, random weights
    batch, prompt, response = (4, 8, 16) if quick else (16, 64, 256)
    torch.manual_seed(0)
    model = LlamaForCausalLM(LlamaConfig(**shape, tie_word_embeddings=True)).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-6)
    ids = torch.randint(0, shape["vocab_size"], (batch, prompt + response), device=device)
    mask = torch.ones(batch, response, device=device)
    advantages = torch.randn(batch, response, device=device)
    config = ActorConfig(strategy="fsdp", rollout_n=1, ppo_micro_batch_size=batch, clip_ratio=0.2)
    hook = ppobr_verl.PPOBRHook(PPOBRSchedule())

    def response_logp() -> tuple[torch.Tensor, torch.Tensor]:
        logits = model(input_ids=ids).logits[:, prompt - 1:-1].float()
        return categorical_log_prob_entropy(logits, ids[:, prompt:])

    with torch.no_grad():
        old, entropy = response_logp()
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def update(mode: str) -> float:
        sync()
        t0 = time.perf_counter()
        if mode == "ppobr":  # the driver's part: the hook's step, the thresholds installed
            ppobr_verl.install(hook.step(entropy=float(entropy.mean()), rewards=advantages.mean(1).tolist(),
                                         step=hook.iteration, total_steps=100))
        logp, _ = response_logp()
        loss, _ = get_policy_loss_fn(mode)(old, logp, advantages, mask, "token-mean", config)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()
        return time.perf_counter() - t0

    out: dict[str, Any] = {"model": "tiny Llama" if quick else "SmolLM2-135M's shape (random weights)",
                           "batch": batch, "response_tokens": batch * response, "repeats": repeats}
    for mode in ("vanilla", "ppobr"):
        update(mode)  # warm-up (kernels, allocator)
    seconds: dict[str, list[float]] = {"vanilla": [], "ppobr": []}
    for _ in range(repeats):  # interleaved, so a drift in the machine's speed hits both alike
        for mode in ("vanilla", "ppobr"):
            seconds[mode].append(update(mode))
    for mode, s in seconds.items():
        med = float(np.median(s))
        out[mode] = {"median_s": med, "tokens_per_s": batch * response / med}
    out["ppobr_overhead"] = out["ppobr"]["median_s"] / out["vanilla"]["median_s"] - 1
    return out


FIGURES = ("hopper", "pong", "cartpole", "agreement", "compile", "verl")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.device_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N or mps")
    p.add_argument("--quick", action="store_true", help="a few minutes on a CPU: smaller runs")
    p.add_argument("--only", nargs="+", choices=FIGURES, metavar="FIGURE",
                   help=f"measure only these ({', '.join(FIGURES)}); e.g. `--only verl` in verl's environment")
    add_out_argument(p)  # auto: benchmarks/results/device/<name>
    args = p.parse_args(argv)
    device = resolve_device(args.device, wants_accelerator=True)
    q = args.quick
    import torch

    name = torch.cuda.get_device_name(torch.device(device)) if device.startswith("cuda") else \
        (cpu_model() or platform.machine()) if device == "cpu" else device
    res: dict[str, Any] = {"device": device, "device_name": name, "quick": q, "packages": package_versions(),
                           "date": time.strftime("%Y-%m-%d")}
    t_all = time.perf_counter()
    want = set(args.only or FIGURES)
    if "hopper" in want:
        res["hopper"] = {str(k): hopper(device, k, 4096 if q else (32_768 if k < 32 else 16_384))
                         for k in ((1, 4) if q else (1, 8, 32))}
    if "pong" in want:
        res["pong"] = {"sync": pong(device, 4096 if q else 100_000, "sync")}
        if not q:
            res["pong"]["envpool"] = pong(device, 100_000, "envpool")
    if "cartpole" in want:
        res["cartpole"] = cartpole_to_500(device, 50_000 if q else 500_000)
    if "agreement" in want:
        res["agreement_with_cpu"] = agreement(device, 1 if q else 3)
    if "compile" in want:
        res["compile"] = {str(k): compile_gain(device, k, 5 if q else 8) for k in ((1, 4) if q else (1, 8))}
    if "verl" in want:
        res["verl"] = verl_step(device, q)
    res["seconds"] = time.perf_counter() - t_all
    lines = [f"device check: {device} ({name}), {'quick' if q else 'full'}, {res['seconds']:.0f} s", "",
             "| figure | value |", "|---|---|"]
    for k, v in res.get("hopper", {}).items():
        lines.append(f"| Hopper-v5, {k} run(s), aggregate steps/s | {v['steps_per_s']:,.0f} |")
    for k, v in res.get("pong", {}).items():
        cell = f"{v['steps_per_s']:,.0f} (10M: {v['hours_for_10M']:.1f} h)" if "steps_per_s" in v \
            else f"skipped: {v['skipped']}"
        lines.append(f"| ALE/Pong-v5 ({k}), agent steps/s | {cell} |")
    if "cartpole" in res:
        c = res["cartpole"]
        reached = c["reached_475_at"] or f"not within {c['budget']}"
        lines.append(f"| CartPole-v1, steps to a last-100 mean of 475 | {reached} (best {c['best_last100']:.1f}, "
                     f"{c['seconds']:.0f} s) |")
    for k, v in res.get("agreement_with_cpu", {}).items():
        if isinstance(v, dict):
            verdict = "agree" if v["agree"] else "DIFFER"
            lines.append(f"| {k}: first {v['iterations']} iterations vs the CPU | max rel. diff "
                         f"{v['max_relative_difference']:.1e} ({verdict}) |")
    for k, v in res.get("compile", {}).items():
        be = v["break_even_iterations"]
        lines.append(f"| Hopper-v5, {k} run(s), --compile vs eager, s per iteration once compiled | "
                     f"{v['compiled']['steady_s_per_iteration']:.2f} vs {v['eager']['steady_s_per_iteration']:.2f} "
                     f"({v['speedup']:.2f}x; compiling costs {v['compiled']['first_two_extra_s']:.0f} s, "
                     f"{'repaid after ' + format(be, '.0f') + ' iterations' if be is not None else 'never repaid'}; "
                     f"first iteration's losses within {v['first_iteration_max_relative_difference']:.0e}) |")
        u = v["update_alone_s"]
        lines.append(f"| Hopper-v5, {k} run(s), --compile vs eager, the update alone (s) | {u['compiled']:.2f} vs "
                     f"{u['eager']:.2f} ({v['update_alone_speedup']:.2f}x) |")
    if "verl" in res:
        v = res["verl"]
        if "skipped" in v:
            lines.append(f"| verl actor update, response tokens/s | skipped: {v['skipped']} |")
        else:
            lines.append(f"| verl actor update ({v['model']}, {v['response_tokens']} response tokens), tokens/s: "
                         f"ppobr vs vanilla | {v['ppobr']['tokens_per_s']:,.0f} vs {v['vanilla']['tokens_per_s']:,.0f} "
                         f"(PPO-BR's overhead {100 * v['ppobr_overhead']:+.1f}%, median of {v['repeats']}) |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        out = ROOT / re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-") if args.out == "auto" else Path(args.out)
        rows = [dict(zip(("figure", "value"), (c.strip() for c in ln.strip("|").split(" | ", 1)))) for ln in lines[4:]]
        for path in write_record(out, make_record("device_check", rows, results=res), table):
            print(f"wrote {path}", file=sys.stderr)
    bad = [k for k, v in res.get("agreement_with_cpu", {}).items() if isinstance(v, dict) and not v["agree"]]
    return 1 if bad else 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
