"""Single-agent PPO / PPO-BR for Gymnasium.

    trainer = PPOTrainer(PPOConfig(env="Hopper-v5", total_timesteps=1_000_000))
    trainer.train()

One iteration reads top to bottom in :meth:`PPOTrainer.iteration`: collect a rollout, update
the clip threshold from the rollout's signals, compute advantages, run epochs x minibatches,
log, checkpoint.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ppobr.checkpoint import (
    CheckpointError,
    load_checkpoint,
    numpy_rng_from_json,
    numpy_rng_to_json,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from ppobr.errors import TrainingDivergedError
from ppobr.gae import compute_gae
from ppobr.losses import AdaptiveKLPenalty, clipped_surrogate, value_loss
from ppobr.normalize import ObsNormalizer, RewardScaler
from ppobr.ppo.config import PPOConfig
from ppobr.ppo.envs import check_env_id, check_spaces, env_factory, env_family, is_atari, make_env
from ppobr.ppo.networks import MLPActorCritic, build_actor_critic
from ppobr.ppo.vecenv import EnvPool
from ppobr.runlog import MetricsLogger, RunDir
from ppobr.schedules import ConstantSchedule, EpsilonSchedule, TrainingSignals, as_schedule, parse_schedule

__all__ = ["PPOTrainer", "TrainingDivergedError", "RunExistsError"]

# config fields that may differ between a run and its resumption
RESUME_IGNORED = ("resume", "progress", "tensorboard", "torch_threads", "run_dir")


def clip_grad_norm(params: list[torch.Tensor], max_norm: float) -> None:
    """Global grad-norm clip as torch.nn.utils.clip_grad_norm_, in four fused ops (it is a
    noticeable share of a minibatch step on these small networks)."""
    grads = [p.grad for p in params if p.grad is not None]
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, (max_norm / (total + 1e-6)).clamp(max=1.0))


class RunExistsError(FileExistsError):
    """--run-dir already holds a run and --resume was not given."""


@dataclass
class Rollout:
    """Time-major buffers of one iteration, shape [num_steps, num_envs, ...]."""

    obs: np.ndarray
    actions: np.ndarray
    logprobs: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    next_values: np.ndarray
    entropy_sum: float = 0.0


def resolve_config(config: PPOConfig) -> PPOConfig:
    """Fill presets from the env's family (probing the env's spaces once) and validate."""
    check_env_id(config.env)
    probe = make_env(config.env, config.env_kwargs_dict())
    try:
        check_spaces(probe.observation_space, probe.action_space, config.env)
        family = config.preset if config.preset != "auto" else env_family(config.env, probe.action_space)
    finally:
        probe.close()
    return config.resolved(family)


def build_schedule(cfg: PPOConfig) -> EpsilonSchedule:
    if cfg.uses_kl_penalty:
        return ConstantSchedule(cfg.clip_coef)  # unused by the KL loss; logged as null
    defaults: dict[str, Any] = {"eps0": cfg.clip_coef}
    name = cfg.schedule.split(":")[0].strip()
    if name in ("ppobr", "entropy") and cfg.env.startswith("LunarLander"):
        defaults["lambda1"] = 0.7  # the paper's setting for LunarLander (Appendix A)
    return parse_schedule(cfg.schedule, **defaults)


class PPOTrainer:
    """PPO with a clip threshold given as ``float | EpsilonSchedule`` (or by ``config.schedule``)."""

    def __init__(self, config: PPOConfig, schedule: float | EpsilonSchedule | None = None) -> None:
        self.cfg = cfg = resolve_config(config)
        torch.set_num_threads(cfg.torch_threads)
        self.run = RunDir(cfg.run_dir)
        self._prepare_run_dir()
        self.schedule = build_schedule(cfg) if schedule is None else as_schedule(schedule)

        random.seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)

        self.atari = is_atari(cfg.env)
        self.pool = EnvPool(env_factory(cfg.env, cfg.env_kwargs_dict()), cfg.num_envs, cfg.seed)
        self.obs_space: spaces.Box = self.pool.single_observation_space
        self.act_space = self.pool.single_action_space
        self.discrete = isinstance(self.act_space, spaces.Discrete)
        self.net = build_actor_critic(self.obs_space, self.act_space, atari=self.atari,
                                      hidden=tuple(cfg.hidden_sizes))
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.learning_rate, eps=1e-5)
        self.obs_norm = ObsNormalizer(self.obs_space.shape, cfg.obs_clip) if cfg.normalize_obs else None
        self.reward_scaler = RewardScaler(cfg.num_envs, cfg.gamma, cfg.reward_clip) if cfg.normalize_reward else None
        self.kl_penalty = AdaptiveKLPenalty(cfg.kl_target, cfg.kl_beta) if cfg.uses_kl_penalty else None

        self.iteration = 0
        self.global_step = 0
        self.total_episodes = 0
        self.elapsed = 0.0
        self.recent_returns: deque[float] = deque(maxlen=100)
        self.last_diag: dict[str, float] = {}
        self.next_obs = self._prep_obs(self.pool.reset(), update=True)
        if cfg.resume:
            self._load_for_resume()

    # ---- run directory ---------------------------------------------------------------
    def _prepare_run_dir(self) -> None:
        cfg = self.cfg
        if cfg.resume:
            if not self.run.latest_checkpoint.is_file():
                raise CheckpointError(f"cannot resume: {self.run.latest_checkpoint} does not exist")
            self.run.check_resume_config(cfg.to_dict(), ignore=RESUME_IGNORED)
        else:
            if self.run.config_path.exists() or self.run.latest_checkpoint.exists():
                raise RunExistsError(
                    f"{self.run.path} already holds a run; pass --resume to continue it, or a new "
                    "--run-dir (or delete the directory) to start over"
                )
            self.run.write_config(cfg.to_dict())

    # ---- observations ----------------------------------------------------------------
    def _prep_obs(self, obs: np.ndarray, update: bool = False) -> np.ndarray:
        if self.atari:
            return obs  # uint8 frames; the CNN scales them
        if not np.all(np.isfinite(obs)):
            raise TrainingDivergedError(f"{self.cfg.env} returned a non-finite observation")
        if self.obs_norm is not None:
            return self.obs_norm(obs, update=update)
        return obs.astype(np.float32)

    def _env_actions(self, actions: np.ndarray) -> np.ndarray:
        if self.discrete:
            return actions
        # the env gets the clipped action; the buffer keeps the sampled one (its log-prob)
        return np.clip(actions, self.act_space.low, self.act_space.high)

    # ---- rollout ---------------------------------------------------------------------
    def collect(self) -> tuple[Rollout, list[tuple[float, int]]]:
        cfg = self.cfg
        T, N = cfg.num_steps, cfg.num_envs
        act_shape = () if self.discrete else self.act_space.shape
        buf = Rollout(
            obs=np.zeros((T, N, *self.obs_space.shape), np.uint8 if self.atari else np.float32),
            actions=np.zeros((T, N, *act_shape), np.int64 if self.discrete else np.float32),
            logprobs=np.zeros((T, N), np.float32),
            values=np.zeros((T, N), np.float32),
            rewards=np.zeros((T, N), np.float32),
            terminated=np.zeros((T, N), bool),
            truncated=np.zeros((T, N), bool),
            next_values=np.zeros((T, N), np.float32),
        )
        episodes: list[tuple[float, int]] = []
        policy = self.net.rollout_actor() if isinstance(self.net, MLPActorCritic) else None
        obs = self.next_obs
        entropy_sum = 0.0
        for t in range(T):
            buf.obs[t] = obs
            if policy is not None:
                actions, logp, values, ent = policy.step(obs, self.rng)
            else:
                with torch.no_grad():
                    a, lp, v, e = self.net.act_value(torch.from_numpy(obs))
                actions, logp, values, ent = a.numpy(), lp.numpy(), v.numpy(), e.numpy()
            entropy_sum += float(np.sum(ent))
            res = self.pool.step(self._env_actions(actions))
            done = res.terminated | res.truncated
            obs = self._prep_obs(res.obs, update=True)
            rewards = res.rewards
            if not np.all(np.isfinite(rewards)):
                raise TrainingDivergedError(f"{cfg.env} returned a non-finite reward {rewards}")
            if self.reward_scaler is not None:
                rewards = self.reward_scaler(rewards, done)
            buf.actions[t] = actions
            buf.logprobs[t] = logp
            buf.values[t] = values
            buf.rewards[t] = rewards
            buf.terminated[t] = res.terminated
            buf.truncated[t] = res.truncated
            for i, final in res.final_obs.items():
                if res.truncated[i] and not res.terminated[i]:
                    buf.next_values[t, i] = self._value(self._prep_obs(final[None]))[0]
            episodes.extend(res.episodes)
        self.next_obs = obs
        last_values = self._value(obs) if policy is None else policy.value(obs)
        # V(s_{t+1}): the next step's value, except where the step ended an episode (truncated:
        # the final obs's value, filled above; terminated: masked out by GAE)
        nv = np.concatenate([buf.values[1:], last_values[None].astype(np.float32)], 0)
        buf.next_values = np.where(buf.truncated, buf.next_values, nv)
        buf.entropy_sum = entropy_sum
        return buf, episodes

    def _value(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.net.value(torch.from_numpy(obs)).numpy()

    # ---- one PPO iteration -----------------------------------------------------------
    def iteration_step(self) -> dict[str, Any]:
        cfg = self.cfg
        t0 = time.perf_counter()
        if cfg.anneal_lr:
            lr = cfg.learning_rate * (1.0 - self.iteration / cfg.num_iterations)
            for g in self.optimizer.param_groups:
                g["lr"] = lr
        buf, episodes = self.collect()
        self.global_step += cfg.batch_size
        returns = [r for r, _ in episodes]
        self.recent_returns.extend(returns)
        self.total_episodes += len(episodes)

        # Algorithm 1: the threshold for this iteration's epochs, from this rollout's signals
        mean_entropy = buf.entropy_sum / cfg.batch_size
        t_sched = time.perf_counter()
        epsilon = self.schedule.update(TrainingSignals(
            iteration=self.iteration,
            progress=self.iteration / cfg.num_iterations,
            entropy=mean_entropy,
            max_entropy=math.log(self.act_space.n) if self.discrete else None,
            action_dims=1 if self.discrete else int(np.prod(self.act_space.shape)),
            episode_returns=tuple(returns),
            approx_kl=self.last_diag.get("approx_kl"),
            clip_fraction=self.last_diag.get("clip_fraction"),
        ))
        # the only code a clip-threshold rule adds to an iteration: timed inside the run, so
        # its share of the iteration is immune to what else the machine is doing
        method_s = time.perf_counter() - t_sched

        adv, ret = compute_gae(buf.rewards, buf.values, buf.next_values, buf.terminated,
                               buf.truncated, cfg.gamma, cfg.gae_lambda)
        diag = self.update(buf, adv.astype(np.float32), ret.astype(np.float32), epsilon)
        method_s += diag.pop("_method_s", 0.0)

        var_y = float(np.var(ret))
        explained = float("nan") if var_y == 0 else 1.0 - float(np.var(ret - buf.values)) / var_y
        dt = time.perf_counter() - t0
        self.elapsed += dt
        self.iteration += 1
        row = {
            "iteration": self.iteration,
            "global_step": self.global_step,
            "time_s": round(self.elapsed, 3),
            "epsilon": None if self.kl_penalty is not None else float(epsilon),
            "entropy": mean_entropy,
            "episode_return_mean": float(np.mean(returns)) if returns else None,
            "episode_length_mean": float(np.mean([l for _, l in episodes])) if episodes else None,
            "episode_return_last100": float(np.mean(self.recent_returns)) if self.recent_returns else None,
            "episodes": len(episodes),
            "explained_variance": explained,
            "steps_per_second": cfg.batch_size / dt,
            "schedule_time_s": method_s,
            "learning_rate": self.optimizer.param_groups[0]["lr"],
            **diag,
        }
        for k in ("phi", "rho"):
            if hasattr(self.schedule, k):
                row[f"epsilon_{k}"] = float(getattr(self.schedule, k))
        if self.kl_penalty is not None:
            row["kl_beta"] = self.kl_penalty.beta
        self.last_diag = diag
        return row

    def update(self, buf: Rollout, adv: np.ndarray, ret: np.ndarray, epsilon: float) -> dict[str, float]:
        cfg = self.cfg
        B = cfg.batch_size
        b_obs = torch.from_numpy(buf.obs.reshape(B, *self.obs_space.shape))
        b_act = torch.from_numpy(buf.actions.reshape(B, *buf.actions.shape[2:]))
        b_logp = torch.from_numpy(buf.logprobs.reshape(B))
        b_val = torch.from_numpy(buf.values.reshape(B))
        b_adv = torch.from_numpy(adv.reshape(B))
        b_ret = torch.from_numpy(ret.reshape(B))
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        stats: dict[str, list[torch.Tensor]] = {k: [] for k in
                                               ("policy_loss", "value_loss", "entropy_loss", "approx_kl", "clip_fraction")}
        vclip = cfg.clip_coef if cfg.clip_vloss else None
        grads = [p for p in params if p.requires_grad]
        mb = cfg.minibatch_size
        for _epoch in range(cfg.update_epochs):
            perm = torch.randperm(B)
            # shuffle once per epoch, then every minibatch is a cheap contiguous slice
            e_obs, e_act, e_logp, e_val, e_adv, e_ret = (
                t[perm] for t in (b_obs, b_act, b_logp, b_val, b_adv, b_ret))
            epoch_kl = []
            for start in range(0, B, mb):
                sl = slice(start, start + mb)
                newlogp, entropy, newv = self.net.evaluate(e_obs[sl], e_act[sl])
                mb_adv = e_adv[sl]
                if cfg.norm_adv:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                if self.kl_penalty is not None:
                    pg = self.kl_penalty.loss(newlogp, e_logp[sl], mb_adv)
                else:
                    pg = clipped_surrogate(newlogp, e_logp[sl], mb_adv, epsilon)
                v_loss = value_loss(newv, e_ret[sl], e_val[sl], clip=vclip)
                ent = entropy.mean()
                loss = pg.loss - cfg.ent_coef * ent + cfg.vf_coef * v_loss
                if not torch.isfinite(loss):
                    raise TrainingDivergedError(
                        f"the loss became {float(loss.detach())} at iteration {self.iteration + 1} "
                        f"(policy {float(pg.loss.detach())}, value {float(v_loss.detach())}); training stopped, "
                        f"the last good checkpoint {self.run.latest_checkpoint} is kept"
                    )
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                clip_grad_norm(grads, cfg.max_grad_norm)
                self.optimizer.step()
                stats["policy_loss"].append(pg.loss.detach())
                stats["value_loss"].append(v_loss.detach())
                stats["entropy_loss"].append(ent.detach())
                stats["approx_kl"].append(pg.approx_kl)
                stats["clip_fraction"].append(pg.clip_fraction)
                epoch_kl.append(pg.approx_kl)
            if cfg.target_kl is not None and float(torch.stack(epoch_kl).mean()) > cfg.target_kl:
                break
        out = {k: float(torch.stack(v).mean()) for k, v in stats.items()}
        if self.kl_penalty is not None:
            t_kl = time.perf_counter()
            with torch.no_grad():
                newlogp, _, _ = self.net.evaluate(b_obs, b_act)
                lr_ = newlogp - b_logp
                kl = float(((lr_.exp() - 1) - lr_).mean())
            out["kl_after_update"] = kl
            self.kl_penalty.update(kl)
            out["_method_s"] = time.perf_counter() - t_kl  # KL-PPO's extra forward pass and beta update
        return out

    # ---- the loop --------------------------------------------------------------------
    def train(self, until_step: int | None = None) -> list[dict[str, Any]]:
        """Train until ``total_timesteps`` (or, in whole iterations, until ``until_step``, after
        which a checkpoint is written so a later ``--resume`` continues); return the rows."""
        cfg = self.cfg
        logger = MetricsLogger(self.run, total_steps=cfg.num_iterations * cfg.batch_size,
                               resume_iteration=self.iteration if cfg.resume or self.iteration else None,
                               resume_step=self.global_step, tensorboard=cfg.tensorboard,
                               progress=cfg.progress)
        rows = []
        try:
            while self.iteration < cfg.num_iterations:
                if until_step is not None and self.global_step >= until_step:
                    break
                row = self.iteration_step()
                logger.log(row)
                rows.append(row)
                stop = until_step is not None and self.global_step >= until_step
                if (self.iteration % cfg.checkpoint_every == 0 or stop
                        or self.iteration == cfg.num_iterations):
                    logger.sync()
                    self.save()
        finally:
            logger.close()
        return rows

    # ---- checkpoints -----------------------------------------------------------------
    def state_payload(self) -> dict[str, Any]:
        envs = self.pool.state_dict()
        return {
            "kind": "ppo",
            "config": json.dumps(self.cfg.to_dict()),
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "schedule": json.dumps(self.schedule.state_dict()),
            "kl_penalty": None if self.kl_penalty is None else json.dumps(self.kl_penalty.state_dict()),
            "obs_norm": None if self.obs_norm is None else json.dumps(self.obs_norm.state_dict()),
            "reward_scaler": None if self.reward_scaler is None else json.dumps(self.reward_scaler.state_dict()),
            "rng": rng_state(),
            "action_rng": numpy_rng_to_json(self.rng),
            "counters": {"iteration": self.iteration, "global_step": self.global_step,
                         "episodes": self.total_episodes, "time_s": self.elapsed},
            "recent_returns": list(self.recent_returns),
            "last_diag": json.dumps(self.last_diag),
            "envs": {
                "seed": envs["seed"],
                "obs": torch.from_numpy(np.ascontiguousarray(envs["obs"])),
                "slots": [{**s, "actions": torch.from_numpy(np.ascontiguousarray(s["actions"]))}
                          for s in envs["slots"]],
            },
        }

    def save(self, path: str | os.PathLike[str] | None = None) -> Path:
        """Write a checkpoint (default ``RUN_DIR/checkpoints/latest.pt``), atomically."""
        return save_checkpoint(path or self.run.latest_checkpoint, self.state_payload())

    def _load_for_resume(self) -> None:
        ckpt = load_checkpoint(self.run.latest_checkpoint)
        if ckpt.get("kind") != "ppo":
            raise CheckpointError(f"{self.run.latest_checkpoint} is not a single-agent ppobr checkpoint")
        try:
            self.net.load_state_dict(ckpt["net"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.schedule.load_state_dict(json.loads(ckpt["schedule"]))
            if self.kl_penalty is not None:
                self.kl_penalty.load_state_dict(json.loads(ckpt["kl_penalty"]))
            if self.obs_norm is not None:
                self.obs_norm.load_state_dict(json.loads(ckpt["obs_norm"]))
            if self.reward_scaler is not None:
                self.reward_scaler.load_state_dict(json.loads(ckpt["reward_scaler"]))
            c = ckpt["counters"]
            self.iteration, self.global_step = int(c["iteration"]), int(c["global_step"])
            self.total_episodes, self.elapsed = int(c["episodes"]), float(c["time_s"])
            self.recent_returns = deque(ckpt["recent_returns"], maxlen=100)
            self.last_diag = json.loads(ckpt["last_diag"])
            envs = ckpt["envs"]
            raw = self.pool.load_state_dict({
                "seed": envs["seed"],
                "obs": envs["obs"].numpy(),
                "slots": [{**s, "actions": s["actions"].numpy()} for s in envs["slots"]],
            })
            set_rng_state(ckpt["rng"])
            self.rng = numpy_rng_from_json(ckpt["action_rng"])
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            if isinstance(exc, CheckpointError):
                raise
            raise CheckpointError(
                f"{self.run.latest_checkpoint} does not match this run ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else ''})"
            ) from None
        self.next_obs = self._prep_obs(raw, update=False)

    def close(self) -> None:
        self.pool.close()
