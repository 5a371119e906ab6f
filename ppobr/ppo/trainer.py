"""Single-agent PPO / PPO-BR for Gymnasium.

    trainer = PPOTrainer(PPOConfig(env="Hopper-v5", total_timesteps=1_000_000))
    trainer.train()

One iteration reads top to bottom in :meth:`PPOTrainer.iteration`: collect a rollout, update
the clip threshold from the rollout's signals, compute advantages, run epochs x minibatches,
log, checkpoint.
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ppobr.base import BaseTrainer
from ppobr.checkpoint import CheckpointError
from ppobr.config import RESUME_IGNORED as _SHARED_IGNORED
from ppobr.devices import resolve_device
from ppobr.engine import LossSettings, MemberUpdate, explained_variance, update_members
from ppobr.errors import TrainingDivergedError
from ppobr.families import EnvFamily
from ppobr.fast import covers as fast_covers
from ppobr.functional import upper_threshold
from ppobr.gae import compute_gae
from ppobr.learners import EagerLearner, StackedLearner, compiled
from ppobr.normalize import ObsNormalizer, RewardScaler
from ppobr.ppo.config import PPOConfig
from ppobr.ppo.envs import EnvSource, check_spaces, env_family, env_family_of, env_source, recorded_env
from ppobr.ppo.networks import (
    build_actor_critic,
    build_network,
    load_policy_factory,
    policy_path,
    recorded_policy,
    stackable,
)
from ppobr.ppo.rollout import Rollout, RolloutMixin
from ppobr.ppo.vector import make_vector_env
from ppobr.runlog import RunDir, RunExistsError
from ppobr.schedules import EpsilonSchedule, TrainingSignals, as_schedule, thresholds
from ppobr.spaces import SpacePlan

__all__ = ["PPOTrainer", "TrainingDivergedError", "RunExistsError"]


@dataclass
class IterationWork:
    """One iteration between its rollout and its update (a population updates many at once)."""

    t0: float
    prepare_s: float
    buf: Rollout
    episodes: list[tuple[float, int]]
    mean_entropy: float
    method_s: float
    epsilon: float
    epsilon_high: float | None
    """The upper threshold of an asymmetric clip (clip-higher); None: symmetric."""
    batch: dict[str, torch.Tensor]
    ret: np.ndarray


def resolve_config(config: PPOConfig, env_fn: Callable[[], Any] | None = None) -> PPOConfig:
    """Fill presets from the env's family (probing the env's spaces once) and validate."""
    return resolve_source(config, env_fn)[0]


def resolve_source(config: PPOConfig, env_fn: Callable[[], Any] | None = None
                   ) -> tuple[PPOConfig, EnvSource, SpacePlan, EnvFamily]:
    """Where the envs come from (the config records it: the env's name with its module, or the
    factory's path; a resumption keeps the run's), then :func:`resolve_config`'s presets, what
    the spaces build (:class:`ppobr.spaces.SpacePlan`, read from the probe env) and the env's
    family (:class:`ppobr.families.EnvFamily`: preprocessing, network, device)."""
    run = RunDir(config.run_dir) if config.resume and config.run_dir else None
    saved = run.read_config() if run is not None and run.config_path.is_file() else {}
    env = recorded_env(config.env, saved.get("env"))
    fn = env_fn or config.env_fn or saved.get("env_fn")  # a factory's run resumes on its factory
    source, probe = env_source(env, fn, config.env_kwargs_dict(), config.sticky_actions)
    try:
        plan = check_spaces(probe.observation_space, probe.action_space, source.env, config.obs_keys, probe)
        # a factory's env may have no registered id: its family comes from the env itself
        family = env_family(source.env) if source.fn is None else env_family_of(probe)
        preset = family.preset_for(probe.action_space) if config.preset == "auto" else config.preset
    finally:
        probe.close()
    return replace(config, env=source.env, env_fn=source.env_fn).resolved(preset), source, plan, family


class PPOTrainer(RolloutMixin, BaseTrainer):
    """PPO with a clip threshold given as ``float | EpsilonSchedule`` (or by ``config.schedule``)."""

    kind = "ppo"
    # sync and async step the same envs and resume exactly on each other; envpool starts fresh
    # episodes, with a warning; the fast update and autograd agree to float rounding
    resume_ignored = _SHARED_IGNORED + ("vector_env", "fast_update", "population_processes", "update_path")

    def __init__(self, config: PPOConfig, schedule: float | EpsilonSchedule | None = None, *,
                 env_fn: Callable[[], Any] | None = None, policy: Callable[..., torch.nn.Module] | None = None,
                 _learner: str = "own") -> None:
        if config.seeds:
            raise ValueError("seeds is for a population: train it with ppobr.ppo.PPOPopulation "
                             "(or ppobr train --seeds ...); one PPOTrainer trains one seed")
        # env_fn: a function returning a gymnasium.Env, instead of config.env (see ppobr.ppo.envs)
        # policy: a factory (observation_space, action_space) -> nn.Module (docs/spaces.md);
        # config.json records its path, from which --resume and evaluate rebuild it
        config = replace(config, policy=policy_path(policy)) if policy is not None else recorded_policy(config)
        self.policy_factory = policy if policy is not None else \
            load_policy_factory(config.policy) if ":" in config.policy else None
        self.cfg, self.env_source, self.plan, self.family = resolve_source(config, env_fn)
        self.open_run()
        cfg = self.cfg
        torch.set_num_threads(cfg.torch_threads)
        self.schedules = [cfg.build_schedule() if schedule is None else as_schedule(schedule)]
        self.schedules_from_config = schedule is None
        self.objective = cfg.build_objective()

        random.seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        torch.manual_seed(cfg.seed)
        self.np_rng = np.random.default_rng(cfg.seed)  # the rollout policy's action sampling
        self.torch_rng = torch.Generator().manual_seed(cfg.seed)  # the minibatch permutations

        if cfg.vector_env == "auto":  # a population's envs step at once in workers where cores allow
            kind = "async" if _learner == "deferred" and (os.cpu_count() or 1) > 1 else "sync"
            self.cfg = cfg = replace(cfg, vector_env=kind)
        self.pool = make_vector_env(cfg.vector_env, self.env_source, cfg.num_envs, cfg.seed,
                                    cfg.env_kwargs_dict(), sticky_actions=cfg.sticky_actions,
                                    wrap=self.plan.wrap if self.plan.wrapped else None)
        try:
            self._init_after_pool(cfg, _learner)
        except BaseException:
            self.pool.close()  # async workers must not outlive a trainer that failed to start
            raise

    def _init_after_pool(self, cfg: PPOConfig, learner: str) -> None:
        self.obs_space: spaces.Box = self.pool.single_observation_space
        self.act_space = self.pool.single_action_space
        layout, pi, vf = self.plan.layout, *cfg.arch()
        self.model = self.net = build_network(self.plan, network=self.family.network, pi=pi, vf=vf,
                                              activation=cfg.activation, policy=self.policy_factory,
                                              policy_name=cfg.policy, builtin=build_actor_critic,
                                              lstm_hidden=cfg.lstm_hidden)
        self.recurrent = bool(getattr(self.net, "recurrent", False))
        if self.recurrent:  # each env copy's LSTM state, and whether its next observation starts an episode
            self.lstm_state = self.net.initial_state(cfg.num_envs)
            self.episode_starts = np.ones(cfg.num_envs, bool)
        # a population resolves the device for all its members when it attaches them
        wants = self.family.wants_accelerator(layout.has_image)
        self.device = torch.device(resolve_device(cfg.device, wants_accelerator=wants)) \
            if learner == "own" else torch.device("cpu")
        # normalisation applies to the continuous entries only (not images, one-hots, bits, masks)
        self.obs_columns = layout.continuous_columns
        self.obs_norm = ObsNormalizer(self.obs_space.shape if layout.is_flat else (len(self.obs_columns),),
                                      cfg.obs_clip) if cfg.normalize_obs and len(self.obs_columns) else None
        self.reward_scaler = RewardScaler(cfg.num_envs, cfg.gamma, cfg.reward_clip) if cfg.normalize_reward else None
        self._init_counters()
        self.next_obs = self._prep_obs(self.pool.reset(), update=True)
        self.learner: StackedLearner | EagerLearner | None = None
        self.act_value = self.net.act_value  # the CNN's rollout step (compiled by attach under --compile)
        self.member = 0
        if learner == "own":  # a population attaches its members to one shared learner, then starts them
            self.attach()
            self.start_run()

    def attach(self, learner: StackedLearner | None = None, member: int = 0) -> None:
        """Give this run its learner: an MLP run is member ``member`` of a stacked ``learner``
        (a population of one when None); any other network (the Atari family's CNN, the
        networks built from other spaces, a user's module) trains eagerly with ``torch.optim.Adam``."""
        if learner is not None:
            self.device = learner.net.flat.device
        path = ("fast" if self.cfg.fast_update and fast_covers(self.objective) else "stacked") \
            if stackable(self.net) else "autograd"
        # config.json records the resolved device and which update path the run takes
        self.cfg = replace(self.cfg, device=str(self.device), update_path=path)
        if stackable(self.net):
            self.learner = StackedLearner([self.net], self.cfg.learning_rate, fast=self.cfg.fast_update,
                                          device=self.device, compile=self.cfg.compile) if learner is None else learner
            self.member = member
            self.optimizer = self.learner.optimizers[member]
            self.optimizer.param_groups[0]["lr"] = self.cfg.learning_rate
        else:
            if learner is not None:
                raise ValueError("populations need ppobr's tanh MLP on a flat Box observation; this network "
                                 f"({type(self.net).__name__}) trains one run per process")
            self.net.to(self.device)
            self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.cfg.learning_rate, eps=1e-5)
            evaluate = compiled(self.net.evaluate) if self.cfg.compile else self.net.evaluate
            if self.recurrent:  # a minibatch is whole env sequences: [copies, T, ...]
                seq = self.net.evaluate_sequences
                self.learner = EagerLearner(lambda mb: seq(mb["obs"], mb["act"], mb["start"], mb["state"]),
                                            self.optimizer)
            else:
                self.learner = EagerLearner(lambda mb: evaluate(mb["obs"], mb["act"]), self.optimizer)
            if self.cfg.compile:
                self.act_value = compiled(self.net.act_value)

    def to_device(self, x: np.ndarray) -> torch.Tensor:
        """A host array as a tensor on the run's device: one copy, from pinned memory on CUDA."""
        t = torch.from_numpy(np.ascontiguousarray(x))
        if self.device.type == "cpu":
            return t
        if self.device.type == "cuda":
            t = t.pin_memory()
        return t.to(self.device, non_blocking=True)

    def permutation(self, n: int) -> torch.Tensor:
        """This run's minibatch order for one epoch (its own generator, so a run draws the same
        order alone and in a population)."""
        return torch.randperm(n, generator=self.torch_rng)

    @property
    def schedule(self) -> EpsilonSchedule:
        """The run's one schedule."""
        return self.schedules[0]

    @property
    def rng(self) -> np.random.Generator:
        return self.np_rng

    # ---- observations ----------------------------------------------------------------
    def _prep_obs(self, obs: np.ndarray, update: bool = False) -> np.ndarray:
        if self.family.obs_dtype is not None:  # the family's own storage (Atari: uint8 frames the CNN scales)
            return np.asarray(obs, self.family.obs_dtype)
        if not self.plan.layout.is_flat:
            return self._prep_stored(obs, update)
        if not np.isfinite(obs).all():
            raise self.diverged(f"{self.cfg.env} returned a non-finite observation")
        if self.obs_norm is not None:
            return self.obs_norm(obs, update=update)
        return obs.astype(np.float32)

    def _prep_stored(self, obs: np.ndarray, update: bool) -> np.ndarray:
        """Observations of any other space in their stored form (:class:`ppobr.spaces.ObsLayout`;
        packed with the action mask by the envs' wrapper): masks checked (``update``: the
        observations the policy acts on next), continuous columns normalised."""
        if update:
            self.plan.check_masks(obs)
        out = np.array(obs, self.plan.layout.store_dtype, copy=self.obs_norm is not None)
        if out.dtype == np.float32 and not np.isfinite(out).all():
            raise self.diverged(f"{self.cfg.env} returned a non-finite observation")
        if self.obs_norm is not None:
            flat = out.reshape(len(out), -1)
            flat[:, self.obs_columns] = self.obs_norm(flat[:, self.obs_columns], update=update)
        return out

    def _env_actions(self, actions: np.ndarray) -> np.ndarray:
        # a Dict / Tuple action goes to the envs' wrapper as it is stored; otherwise the env gets
        # the clipped (Box) or shifted (start) action, and the buffer keeps the sampled one
        return actions if self.plan.actions.composite else self.plan.actions.env_actions(actions)

    # ---- one PPO iteration -----------------------------------------------------------
    def update(self, work: IterationWork) -> MemberUpdate:
        """The epochs of a single run: a population of one."""
        (res,) = update_members({k: v.unsqueeze(0) for k, v in work.batch.items()}, self.learner,
                                objective=self.objective, settings=self.loss_settings(),
                                coef=torch.tensor([self.objective.coefficient(work.epsilon)]),
                                permutations=[self.permutation], coef_high=self.coef_high([work]))
        return res

    def coef_high(self, works: list[IterationWork | None]) -> torch.Tensor | None:
        """The upper thresholds of these iterations' members, where any clips asymmetrically
        (a member without work, or a symmetric one, gets its lower threshold); else None."""
        if not self.objective.uses_epsilon or all(w is None or w.epsilon_high is None for w in works):
            return None
        return torch.tensor([0.0 if w is None else upper_threshold(w.epsilon, w.epsilon_high) for w in works])

    def loss_settings(self) -> LossSettings:
        if self.recurrent:  # a minibatch is num_envs / num_minibatches whole env sequences
            return LossSettings.from_config(self.cfg, self.cfg.num_envs // self.cfg.num_minibatches)
        return LossSettings.from_config(self.cfg, self.cfg.minibatch_size)

    def prepare(self, rollout: tuple[Rollout, list[tuple[float, int]]] | None = None,  # type: ignore[override]
                rollout_s: float = 0.0) -> IterationWork:
        """Everything of one iteration before the epochs: the rollout (collected here unless
        given, with the seconds it took), the threshold step from its signals (Algorithm 1)
        and the advantages, as the update's batch."""
        cfg = self.cfg
        t0 = time.perf_counter() - rollout_s
        if rollout is None:
            self.anneal_learning_rate()
        buf, episodes = self.collect() if rollout is None else rollout
        mean_entropy = buf.entropy_sum / cfg.batch_size
        method_s = self.step_schedules([TrainingSignals(
            iteration=self.iteration,
            progress=self.iteration / cfg.num_iterations,
            entropy=mean_entropy,
            max_entropy=self.max_entropy(buf.obs),
            action_dims=self.plan.actions.action_dims,
            episode_returns=tuple(r for r, _ in episodes),
            approx_kl=self.last_diag.get("approx_kl"),
            clip_fraction=self.last_diag.get("clip_fraction"),
        )])
        adv, ret = compute_gae(buf.rewards, buf.values, buf.next_values, buf.terminated,
                               buf.truncated, cfg.gamma, cfg.gae_lambda)
        B = cfg.batch_size
        if self.recurrent:
            batch = self._sequence_batch(buf, adv, ret)
        else:
            batch = {
                "obs": self.to_device(buf.obs.reshape(B, *buf.obs.shape[2:])),
                "act": self.to_device(buf.actions.reshape(B, *buf.actions.shape[2:])),
                "logp": self.to_device(buf.logprobs.reshape(B)),
                "value": self.to_device(buf.values.reshape(B)),
                "adv": self.to_device(adv.reshape(B).astype(np.float32)),
                "ret": self.to_device(ret.reshape(B).astype(np.float32)),
            }
        low, high = thresholds(self.schedule)
        return IterationWork(t0=t0, prepare_s=time.perf_counter() - t0, buf=buf, episodes=episodes,
                             mean_entropy=mean_entropy, method_s=method_s, epsilon=low, epsilon_high=high,
                             batch=batch, ret=ret)

    def _sequence_batch(self, buf: Rollout, adv: np.ndarray, ret: np.ndarray) -> dict[str, torch.Tensor]:
        """The batch of a recurrent policy: env copies first, then time (``[N, T, ...]``), with
        each step's episode-start flag and each copy's state at the rollout's start."""
        def seq(x: np.ndarray, dtype=None) -> torch.Tensor:
            x = np.ascontiguousarray(np.swapaxes(x, 0, 1))
            return self.to_device(x if dtype is None else x.astype(dtype))

        return {"obs": seq(buf.obs), "act": seq(buf.actions), "logp": seq(buf.logprobs), "value": seq(buf.values),
                "adv": seq(adv, np.float32), "ret": seq(ret, np.float32), "start": seq(buf.starts, np.float32),
                "state": buf.state0.transpose(0, 1).contiguous().to(self.device)}

    def _evaluate_batch(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The batch's log-probs under the current policy (KL-PPO's step after the epochs)."""
        if self.recurrent:
            return self.net.evaluate_sequences(batch["obs"], batch["act"], batch["start"], batch["state"])[0]
        return self.net.evaluate(batch["obs"], batch["act"])[0]

    def max_entropy(self, obs: np.ndarray) -> float | None:
        """PPO-BR's entropy normaliser: the sum of the action factors' maximum entropies (None
        with a Box factor); with an action mask, the mean over these states of the maximum over
        their legal actions (docs/spaces.md)."""
        masks = self.plan.layout.masks(obs)
        if masks is None:
            return self.plan.actions.max_entropy()
        per_state = self.plan.actions.max_entropy(torch.from_numpy(masks.reshape(-1, masks.shape[-1])))
        return None if per_state is None else float(per_state.mean())

    def finish(self, work: IterationWork, res: MemberUpdate, update_s: float) -> dict[str, Any]:
        """The iteration after its epochs: KL-PPO's beta step, the counters and the metrics row.
        ``update_s`` is this run's share of the update's wall time."""
        if res.nonfinite is not None:
            raise self.loss_diverged(*res.nonfinite)
        t_finish = time.perf_counter()
        cfg = self.cfg
        diag = dict(res.stats)
        kl_diag, kl_s = self.kl_step(lambda: self._evaluate_batch(work.batch), work.batch["logp"])
        diag.update(kl_diag)
        method_s = work.method_s + kl_s  # KL-PPO's extra forward pass and beta update count as the method's
        episodes = work.episodes
        returns = [r for r, _ in episodes]
        self.global_step += cfg.batch_size
        self.recent_returns.extend(returns)
        self.total_episodes += len(episodes)
        # this run's own seconds: its rollout, its share of the update, its own bookkeeping
        dt = work.prepare_s + update_s + (time.perf_counter() - t_finish)
        self.elapsed += dt
        self.iteration += 1
        row = {
            "iteration": self.iteration,
            "global_step": self.global_step,
            "time_s": round(self.elapsed, 3),
            "epsilon": float(work.epsilon) if self.objective.uses_epsilon else None,
            "entropy": work.mean_entropy,
            "episode_return_mean": float(np.mean(returns)) if returns else None,
            "episode_length_mean": float(np.mean([n for _, n in episodes])) if episodes else None,
            "episode_return_last100": float(np.mean(self.recent_returns)) if self.recent_returns else None,
            "episodes": len(episodes),
            "explained_variance": explained_variance(work.ret, work.buf.values),
            "steps_per_second": cfg.batch_size / dt,
            "schedule_time_s": method_s,
            "learning_rate": self.optimizer.param_groups[0]["lr"],
            **diag,
            **self.schedule_metrics(),
            **self.objective_metrics(),
        }
        if work.epsilon_high is not None and self.objective.uses_epsilon:
            row["epsilon_high"] = float(work.epsilon_high)
        self.last_diag = diag
        return row

    # ---- checkpoints: what only this trainer has ------------------------------------
    def _extra_state(self) -> dict[str, Any]:
        envs = self.pool.state_dict()
        return {
            "torch_rng": self.torch_rng.get_state(),
            "obs_norm": None if self.obs_norm is None else self.obs_norm.state_dict(),
            "reward_scaler": None if self.reward_scaler is None else self.reward_scaler.state_dict(),
            # the LSTM's state of each env copy, and which copies start an episode next: resume is exact
            "lstm_state": self.lstm_state.clone() if self.recurrent else None,
            "episode_starts": torch.from_numpy(self.episode_starts.copy()) if self.recurrent else None,
            "envs": {
                "backend": envs["backend"],
                "steps": int(envs.get("steps", 0)),
                "seed": envs["seed"],
                "obs": torch.from_numpy(np.ascontiguousarray(envs["obs"])),
                "slots": [{**s, "actions": torch.from_numpy(np.ascontiguousarray(s["actions"]))}
                          for s in envs["slots"]],
            },
        }

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        if extra.get("torch_rng") is not None:
            self.torch_rng.set_state(extra["torch_rng"])
        else:  # written before runs had their own permutation generator
            self.torch_rng.manual_seed(self.cfg.seed + self.iteration)
        if self.obs_norm is not None:
            self.obs_norm.load_state_dict(extra["obs_norm"])
        if self.reward_scaler is not None:
            self.reward_scaler.load_state_dict(extra["reward_scaler"])
        envs = extra["envs"]
        raw = self.pool.load_state_dict({
            "backend": envs.get("backend", "sync"),
            "steps": int(envs.get("steps", 0)),
            "seed": envs["seed"],
            "obs": envs["obs"].numpy(),
            "slots": [{**s, "actions": s["actions"].numpy()} for s in envs["slots"]],
        })
        self.next_obs = self._prep_obs(raw, update=False)
        if self.recurrent:
            if extra.get("lstm_state") is None:
                raise CheckpointError("the checkpoint has no LSTM state, but this run uses --policy lstm")
            self.lstm_state = extra["lstm_state"].clone()
            self.episode_starts = extra["episode_starts"].numpy().astype(bool)

    def close(self) -> None:
        self.pool.close()
