"""Multi-agent PPO (IPPO / MAPPO) over a PettingZoo Parallel env, one clipping threshold per agent.

One iteration, as :meth:`MARLTrainer.prepare`, :meth:`~MARLTrainer.update` and
:meth:`~MARLTrainer.finish` (the skeleton, the threshold step, the loop, the run lifecycle and
checkpoints are the shared base trainer, :mod:`ppobr.base`; the epochs are :mod:`ppobr.engine`):

1. **collect** ``num_steps`` lock-step env steps from ``num_envs`` copies; every array has the
   agent axis in ``possible_agents`` order and an ``alive`` mask;
2. **schedules**: each agent's ``EpsilonSchedule`` reads that agent's mean policy entropy and the
   returns of its episodes that ended (or one shared schedule reads the team's);
3. **advantages** with :func:`ppobr.gae.compute_gae`: dead steps count as terminal, so the
   recursion never crosses them, and truncated agents bootstrap from the observation they
   really reached;
4. **epochs × minibatches** of the clipped surrogate with a per-agent epsilon tensor, the
   (normalised, clipped) value loss and an entropy bonus — every mean masked to alive steps;
5. **log** one metrics row, and checkpoint at iteration boundaries.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from ppobr.base import BaseTrainer
from ppobr.devices import resolve_device
from ppobr.engine import LossSettings, explained_variance, update_epochs
from ppobr.env_sources import callable_path
from ppobr.functional import upper_threshold
from ppobr.gae import compute_gae
from ppobr.learners import compiled
from ppobr.marl.config import RESUME_IGNORED, MARLConfig
from ppobr.marl.envs import (
    EnvSpec,
    check_parallel_api,
    load_env_factory,
    run_env,
)
from ppobr.marl.networks import ActorCritic, NumpyActorCritic, ValueNorm
from ppobr.marl.rollout import Rollout, SpacesMixin, describe_for, lstm_refusals, recorded_policy
from ppobr.marl.thresholds import SchedulesArg, build_schedules
from ppobr.marl.vecenv import VecStep
from ppobr.marl.vecenv_async import make_vectoriser
from ppobr.runlog import RunDir
from ppobr.schedules import EpsilonSchedule, TrainingSignals, thresholds

__all__ = ["MARLTrainer", "train"]

# preset fields whose value a resumed run keeps from its start when the command line leaves them
# unset (fresh_env_per_episode was always on before the mpe preset turned it off)
KEPT_ON_RESUME = ("fresh_env_per_episode",)

# metrics that depend on the wall clock, so they differ between otherwise identical runs
TIMING_KEYS = ("time_s", "steps_per_second", "schedule_time_s")


@dataclass
class Work:
    """One iteration between its rollout and its update."""

    t_start: float
    batch: dict[str, torch.Tensor]
    eps: torch.Tensor
    eps_high: torch.Tensor | None
    sched_s: float
    ent_buf: torch.Tensor
    alive_f: torch.Tensor
    agent_steps: torch.Tensor
    ent_agent: torch.Tensor
    returns_by_agent: dict[str, list[float]]
    episodes: list[Any]
    ret: torch.Tensor
    values: torch.Tensor
    value_rows: torch.Tensor


class MARLTrainer(SpacesMixin, BaseTrainer):
    """Owns the env copies, the networks, the optimiser and the schedules of one run.

    ``schedule`` (optional) overrides ``config.schedule``: a float or one schedule (shared by
    the team, so ``per_agent=False``), a sequence or a ``{agent: schedule}`` mapping with one
    per agent in ``possible_agents`` order, or a zero-argument factory called once per schedule.
    Live schedule objects are resumed in place, so user-defined schedules resume exactly.
    """

    kind = "marl"
    resume_ignored = RESUME_IGNORED + ("vector_env",)  # sync and async restore the same snapshots

    def __init__(self, config: MARLConfig, make_env: Callable[[], Any] | None = None,
                 schedule: SchedulesArg = None, *, env_fn: Callable[..., Any] | None = None,
                 policy: Callable[..., Any] | None = None) -> None:
        env, factory = run_env(config, env_fn, make_env)  # env_fn (make_env: its older name): a ParallelEnv's
        self.cfg = self._resumed_defaults(replace(config, env=env)).resolved()
        self.open_run()
        cfg = self.cfg
        torch.set_num_threads(cfg.torch_threads)
        self.make_env = factory or load_env_factory(cfg.env, cfg.env_kwargs_dict())
        probe = self.make_env()
        try:
            self.spec: EnvSpec
            self.policy_factory = recorded_policy(cfg, policy)  # a user's (obs_space, action_space) -> Module
            self.spec, self.groups = describe_for(probe, cfg, self.policy_factory is not None)  # None: fast path
            if cfg.check_env:
                check_parallel_api(self.make_env)
            self.centralized = cfg.algo == "mappo"
            if self.groups is not None:  # any other spaces, or --policy lstm (ppobr.marl.spaces)
                lstm_refusals(cfg)
                self._spaces_setup(probe)
        finally:
            probe.close()
        torch.manual_seed(cfg.seed)
        self.np_rng = np.random.default_rng(cfg.seed)  # minibatch order
        A = self.spec.num_agents
        self.vec = make_vectoriser(cfg.vector_env, self.make_env, cfg.num_envs, self.spec, seed=cfg.seed + 1,
                                   with_state=self.centralized, lean_aec_step=cfg.lean_aec_step,
                                   fresh_env_per_episode=cfg.fresh_env_per_episode)
        with self.vec.closed_on_error():
            # small MLPs: auto is the CPU (ppobr.devices); the rollout's numpy policy reads host weights
            self.device = torch.device(resolve_device(cfg.device, wants_accelerator=False))
            self.cfg = cfg = replace(cfg, device=str(self.device), vector_env=self.vec.backend)  # recorded as resolved
            self.model = self.agent = (self._spaces_network() if self.groups is not None else ActorCritic(
                self.spec, centralized=self.centralized, share=cfg.share_parameters,
                hidden=cfg.hidden_size)).to(self.device)
            self.optimizer = _adam(self.agent.parameters(), lr=cfg.learning_rate)
            self.value_norm = ValueNorm(A, shared=cfg.share_parameters, enabled=cfg.value_norm,
                                        groups=self.value_groups())
            self.objective = cfg.build_objective()
            self.schedules: list[EpsilonSchedule] = self._build_schedules(schedule)
            self.schedules_from_config = schedule is None
            self._init_counters()
            if not cfg.resume:  # a resumed run's envs are restored from its checkpoint instead
                self.current = self.vec.reset()
            self.start_run()

    def _build_schedules(self, schedule: SchedulesArg) -> list[EpsilonSchedule]:
        return build_schedules(self.cfg, self.spec.agents, schedule)

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _resumed_defaults(cfg: MARLConfig) -> MARLConfig:
        """On resume, the preset fields of :data:`KEPT_ON_RESUME` left unset take the values the
        run was started with (a run begun before a preset changed continues as it began)."""
        if not (cfg.resume and cfg.run_dir and RunDir(cfg.run_dir).config_path.is_file()):
            return cfg
        saved = RunDir(cfg.run_dir).read_config()
        kept = {k: saved[k] for k in KEPT_ON_RESUME if getattr(cfg, k) is None and k in saved}
        return replace(cfg, **kept)

    def config_record(self) -> dict[str, Any]:
        rec = self.cfg.to_dict()
        rec["agents"] = list(self.spec.agents)
        if self.policy_factory is not None:
            rec["policy_fn"] = callable_path(self.policy_factory)
        return rec

    def epsilons(self) -> torch.Tensor:
        """[A] the (lower) threshold each agent's samples are clipped with this iteration."""
        vals = [s.value for s in self.schedules]
        if len(vals) == 1:
            vals = vals * self.spec.num_agents
        return torch.tensor(vals, dtype=torch.float32)

    def _agent_diag(self, i: int, team: dict[str, float | None]) -> dict[str, float | None]:
        """Agent ``i``'s own approx KL and clip fraction of the last update (the team's when the
        update did not measure them per agent, as KL-PPO's does not)."""
        out = dict(team)
        for key in ("approx_kl", "clip_fraction"):
            per = self.last_diag.get(f"{key}_per_agent")
            if per is not None and per[i] is not None:
                out[key] = per[i]
        return out

    def epsilons_high(self) -> torch.Tensor | None:
        """[A] the upper thresholds, where any schedule clips asymmetrically (clip-higher); else None."""
        pairs = [thresholds(s) for s in self.schedules]
        if all(high is None for _, high in pairs):
            return None
        vals = [upper_threshold(low, high) for low, high in pairs]
        if len(vals) == 1:
            vals = vals * self.spec.num_agents
        return torch.tensor(vals, dtype=torch.float32)

    def _critic_in(self, obs: torch.Tensor, state: torch.Tensor | None) -> torch.Tensor:
        return self.agent.critic_input(obs, state)

    # ------------------------------------------------------------------ one iteration
    def collect(self) -> Rollout:
        """``num_steps`` lock-step steps of every env copy with the numpy rollout policy
        (numpy throughout: the per-step work is small, torch's dispatch is not); the space
        path's networks step in torch (:meth:`~ppobr.marl.rollout.SpacesMixin.collect_spaces`)."""
        if self.groups is not None:
            return self.collect_spaces()
        cfg, spec, agent = self.cfg, self.spec, self.agent
        T, E, A = cfg.num_steps, cfg.num_envs, spec.num_agents
        policy = NumpyActorCritic(agent)
        rng = self.np_rng
        obs_buf = np.zeros((T, E, A, spec.max_obs_dim), np.float32)
        state_buf = np.zeros((T, E, spec.critic_state_dim), np.float32) if self.centralized else None
        act_shape = (T, E, A) if spec.discrete else (T, E, A, spec.max_action_dim)
        act_buf = np.zeros(act_shape, np.int64 if spec.discrete else np.float32)
        logp_buf, ent_buf, vnorm_buf, rew_buf = (np.zeros((T, E, A), np.float32) for _ in range(4))
        alive_buf, term_buf, trunc_buf = (np.zeros((T, E, A), bool) for _ in range(3))
        boot_norm = np.zeros((T, E, A), np.float32)  # V(final obs), normalised, where a copy truncated
        any_trunc = np.zeros(T, bool)
        reset_buf = np.zeros((T, E), bool)  # the copy's episode ended at this step
        episodes = []
        cur: VecStep = self.current
        for t in range(T):
            action, logp_buf[t], ent_buf[t] = policy.act(cur.obs, rng)
            vnorm_buf[t] = policy.value(cur.obs, cur.state)
            obs_buf[t], act_buf[t], alive_buf[t] = cur.obs, action, cur.alive
            if state_buf is not None:
                state_buf[t] = cur.state
            cur = self.vec.step(act_buf[t])
            rew_buf[t], term_buf[t], trunc_buf[t] = cur.reward, cur.terminated, cur.truncated
            if cur.truncated.any():
                # bootstrap from what the truncated step reached, not the reset observation
                fstate = None
                if self.centralized:
                    fstate = np.where(cur.reset_mask[:, None], cur.final_state, cur.state)
                boot_norm[t] = policy.value(cur.final_obs, fstate)
                any_trunc[t] = True
            if cur.reset_mask is not None:
                reset_buf[t] = cur.reset_mask
            episodes.extend(cur.episodes)
        self.current = cur
        self.global_step += T * E
        last_v = torch.from_numpy(policy.value(cur.obs, cur.state).astype(np.float32))
        obs_buf, act_buf, logp_buf, ent_buf, vnorm_buf, rew_buf = (
            torch.from_numpy(x) for x in (obs_buf, act_buf, logp_buf, ent_buf, vnorm_buf, rew_buf))
        alive_buf, term_buf, trunc_buf, reset_buf = (
            torch.from_numpy(x) for x in (alive_buf, term_buf, trunc_buf, reset_buf))
        state_buf = None if state_buf is None else torch.from_numpy(state_buf)
        # V(final obs) of every agent where a copy truncated, and of the truncated agents alone
        boot_all = torch.where(torch.from_numpy(any_trunc)[:, None, None],
                               self.value_norm.denormalize(torch.from_numpy(boot_norm)), 0.0)
        boot_buf = boot_all * trunc_buf

        return Rollout(obs_buf, state_buf, act_buf, logp_buf, ent_buf, vnorm_buf, rew_buf, alive_buf,
                       term_buf, trunc_buf, reset_buf, boot_all, boot_buf, last_v, episodes)

    def _signals(self, ent_buf: torch.Tensor, alive_f: torch.Tensor, episodes: list[Any], ro: Rollout):
        """Each schedule's signals: one per agent (its own entropy, returns, KL and clip
        fraction), or one for the team; and the per-agent statistics the row reports."""
        cfg, spec = self.cfg, self.spec
        agent_steps = alive_f.sum((0, 1))  # [A]
        ent_agent = (ent_buf * alive_f).sum((0, 1)) / agent_steps.clamp(min=1)
        progress = self.iteration / cfg.num_iterations
        returns_by_agent = {a: [ep.returns[a] for ep in episodes if a in ep.returns] for a in spec.agents}
        diag = {"approx_kl": self.last_diag.get("approx_kl"), "clip_fraction": self.last_diag.get("clip_fraction")}
        if cfg.per_agent:
            # an agent absent for the whole rollout gets None: it keeps its threshold; each agent's
            # schedule reads its own samples' KL and clip fraction of the last update
            signals = [None if agent_steps[i] == 0 else TrainingSignals(
                iteration=self.iteration, progress=progress, entropy=float(ent_agent[i]),
                max_entropy=spec.max_entropy(i) if self.groups is None else self.agent_max_entropy(ro, i),
                action_dims=spec.action_dims[i],
                episode_returns=tuple(returns_by_agent[a]), **self._agent_diag(i, diag))
                for i, a in enumerate(spec.agents)]
        else:
            team_ent = float((ent_buf * alive_f).sum() / alive_f.sum().clamp(min=1))
            signals = [TrainingSignals(
                iteration=self.iteration, progress=progress, entropy=team_ent,
                max_entropy=(math.log(spec.max_action_dim) if spec.discrete else None) if self.groups is None
                else self.team_max_entropy(ro),
                action_dims=spec.max_action_dim,
                episode_returns=tuple(ep.team_mean for ep in episodes), **diag)]
        return signals, agent_steps, ent_agent, returns_by_agent

    def prepare(self) -> Work:
        """The rollout, each schedule's step from its own agent's signals (or the team's), the
        advantages and the update's batch (a sample is one env-time step, all its agents)."""
        cfg, spec = self.cfg, self.spec
        T, E, A = cfg.num_steps, cfg.num_envs, spec.num_agents
        t_start = time.perf_counter()
        self.anneal_learning_rate()
        ro = self.collect()
        (obs_buf, state_buf, act_buf, logp_buf, ent_buf, vnorm_buf, rew_buf, alive_buf, term_buf,
         trunc_buf, reset_buf, boot_all, boot_buf, last_v, episodes) = list(vars(ro).values())[:15]

        # ---- 2. schedules: each agent's own entropy and returns
        alive_f = alive_buf.float()
        signals, agent_steps, ent_agent, returns_by_agent = self._signals(ent_buf, alive_f, episodes, ro)
        sched_s = self.step_schedules(signals)
        eps = self.epsilons()

        # ---- 3. advantages (in return units; the critic works in normalised units)
        if cfg.dead_agents == "mask":
            values = self.value_norm.denormalize(vnorm_buf) * alive_f
            next_values = torch.cat([values[1:], self.value_norm.denormalize(last_v).unsqueeze(0)])
            next_values = torch.where(trunc_buf, boot_buf, next_values)
            dead_or_term = term_buf | ~alive_buf  # a dead step ends the recursion like a terminal
            adv, ret = compute_gae(rew_buf, values, next_values, dead_or_term, trunc_buf,
                                   cfg.gamma, cfg.gae_lambda)
            value_rows = alive_buf
        else:
            # MAPPO's rule: a dead agent stays in the batch (zero observation + its id); its
            # reward is the team's (the mean over the agents that acted) and its episode is the
            # team's, so its value target follows the team until the copy's episode ends
            team_rew = (rew_buf * alive_f).sum(-1, keepdim=True) / alive_f.sum(-1, keepdim=True).clamp(min=1)
            rewards = torch.where(alive_buf, rew_buf, team_rew)
            team_trunc = (reset_buf & trunc_buf.any(-1)).unsqueeze(-1).expand(T, E, A)
            team_term = (reset_buf.unsqueeze(-1) & ~team_trunc).expand(T, E, A)
            values = self.value_norm.denormalize(vnorm_buf)
            next_values = torch.cat([values[1:], self.value_norm.denormalize(last_v).unsqueeze(0)])
            next_values = torch.where(team_trunc, boot_all, next_values)
            adv, ret = compute_gae(rewards, values, next_values, team_term, team_trunc,
                                   cfg.gamma, cfg.gae_lambda)
            value_rows = torch.ones_like(alive_buf)
        self.value_norm.update(ret, value_rows)
        ret_norm = self.value_norm.normalize(ret)

        B = T * E
        batch = {
            "obs": obs_buf.reshape(B, A, -1),
            "act": act_buf.reshape(B, A, *act_buf.shape[3:]),
            "logp": logp_buf.reshape(B, A), "adv": adv.reshape(B, A), "ret": ret_norm.reshape(B, A),
            "value": vnorm_buf.reshape(B, A),
        }
        # every agent alive at every step (simple_spread, multiwalker before a fall): the masks
        # would select everything, so they are left out and every mean is a plain mean
        if not bool(alive_buf.all()):
            batch["mask"] = alive_buf.reshape(B, A)
            if cfg.dead_agents == "zero-state":  # the critic also learns from the dead rows
                batch["value_mask"] = value_rows.reshape(B, A)
        if state_buf is not None:
            batch["state"] = state_buf.reshape(B, -1)
        if self.recurrent:  # whole env sequences, [E, T, A, ...]
            batch = self.sequence_batch(batch, ro)
        if self.device.type != "cpu":  # GAE and the value normaliser ran on the host
            batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

        return Work(t_start, batch, eps, self.epsilons_high(), sched_s, ent_buf, alive_f, agent_steps, ent_agent,
                    returns_by_agent, episodes, ret, values, value_rows)

    def update(self, work: Work) -> dict[str, Any]:
        """The epochs (:func:`ppobr.engine.update_epochs`); a loss that stops being finite
        raises :class:`~ppobr.errors.TrainingDivergedError`."""
        cfg, batch, eps = self.cfg, work.batch, work.eps
        B = cfg.num_steps * cfg.num_envs
        if self._forward is None:  # built once, so that --compile compiles it once
            self._forward = compiled(self._minibatch_forward) if cfg.compile else self._minibatch_forward
        return update_epochs(
            batch, self._forward, objective=self.objective, epsilon=eps, optimizer=self.optimizer,
            settings=LossSettings.from_config(cfg, (cfg.num_envs if self.recurrent else B) // cfg.num_minibatches),
            permutation=lambda n: torch.from_numpy(self.np_rng.permutation(n)),
            on_nonfinite=self.loss_diverged, epsilon_high=work.eps_high)

    _forward: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, ...]] | None = None

    def _minibatch_forward(self, mb: dict[str, torch.Tensor]):
        if self.groups is not None:
            return self.agent.evaluate(mb)
        new_logp, new_ent = self.agent.evaluate_actions(mb["obs"], mb["act"])
        return new_logp, new_ent, self.agent.value(self._critic_in(mb["obs"], mb.get("state")))

    def finish(self, work: Work, stats: dict[str, Any], update_s: float) -> dict[str, Any]:
        """KL-PPO's step, the counters and the metrics row."""
        cfg, spec, batch, eps = self.cfg, self.spec, work.batch, work.eps
        T, E = cfg.num_steps, cfg.num_envs
        episodes, ent_buf, alive_f = work.episodes, work.ent_buf, work.alive_f
        agent_steps, ent_agent, returns_by_agent = work.agent_steps, work.ent_agent, work.returns_by_agent
        ret, values, value_rows, t_start = work.ret, work.values, work.value_rows, work.t_start
        kl_diag, kl_s = self.kl_step((lambda: self._minibatch_forward(batch)[0]) if self.groups is not None else
                                     (lambda: self.agent.evaluate_actions(batch["obs"], batch["act"])[0]),
                                     batch["logp"], batch.get("mask"))
        stats.update(kl_diag)
        sched_s = work.sched_s + kl_s  # KL-PPO's extra forward pass and beta update count as the method's
        self.iteration += 1
        self.total_episodes += len(episodes)
        # how often each agent's clip binds, and its KL
        clip_per_agent = self.per_agent(stats.pop("clip_fraction_per", None), batch)
        kl_per_agent = self.per_agent(stats.pop("approx_kl_per", None), batch)
        self.last_diag = {"approx_kl": stats["approx_kl"], "clip_fraction": stats["clip_fraction"]}
        if clip_per_agent is not None:
            self.last_diag.update(approx_kl_per_agent=kl_per_agent, clip_fraction_per_agent=clip_per_agent)

        # ---- 5. the metrics row
        self.recent_returns.extend(ep.team_mean for ep in episodes)
        explained = explained_variance(ret[value_rows], values[value_rows])
        dt = time.perf_counter() - t_start
        self.elapsed += dt
        row: dict[str, Any] = {
            "iteration": self.iteration,
            "global_step": self.global_step,
            "agent_steps": int(agent_steps.sum()),
            "time_s": self.elapsed,
            "steps_per_second": T * E / dt,
            "schedule_time_s": sched_s,
            "episodes": len(episodes),
            "episode_return_mean": _mean([ep.team_mean for ep in episodes]),
            "episode_return_last100": _mean(list(self.recent_returns)),
            "episode_length_mean": _mean([ep.length for ep in episodes]),
            "entropy": float((ent_buf * alive_f).sum() / alive_f.sum().clamp(min=1)),
            "epsilon": float(eps.mean()) if self.objective.uses_epsilon else None,
            "learning_rate": self.optimizer.param_groups[0]["lr"],
            **stats,
            "explained_variance": explained,
            **self.schedule_metrics(spec.agents if cfg.per_agent else None),
        }
        row.update(self.objective_metrics())
        if work.eps_high is not None and self.objective.uses_epsilon:
            row["epsilon_high"] = float(work.eps_high.mean())
        for i, a in enumerate(spec.agents):
            row[f"epsilon/{a}"] = float(eps[i]) if self.objective.uses_epsilon else None
            if work.eps_high is not None and self.objective.uses_epsilon:
                row[f"epsilon_high/{a}"] = float(work.eps_high[i])
            row[f"entropy/{a}"] = float(ent_agent[i]) if agent_steps[i] > 0 else None
            row[f"episode_return_mean/{a}"] = _mean(returns_by_agent[a])
            row[f"clip_fraction/{a}"] = clip_per_agent[i] if clip_per_agent is not None else None
            row[f"approx_kl/{a}"] = kl_per_agent[i] if kl_per_agent is not None else None
        return row

    def close(self) -> None:
        self.vec.close()

    # ------------------------------------------------------------------ checkpoints
    def _extra_state(self) -> dict[str, Any]:
        return {"value_norm": self.value_norm.state_dict(), "envs": self.vec.snapshot(), **self.recurrent_state()}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self.value_norm.load_state_dict(extra["value_norm"])
        self.current = self.vec.restore(extra["envs"])
        self.load_recurrent_state(extra)


def _adam(params, lr: float) -> torch.optim.Adam:
    """Adam with eps 1e-5, fused where this torch has CPU-fused Adam (2.4+): one kernel over
    all parameters instead of a dozen small ops per tensor, which is ~30% of an update step on
    these small networks. The choice is saved with the optimizer state, so a resumed run
    steps as it began."""
    try:
        return torch.optim.Adam(params, lr=lr, eps=1e-5, fused=True)
    except (RuntimeError, TypeError):  # torch < 2.4: no fused Adam on CPU
        return torch.optim.Adam(params, lr=lr, eps=1e-5, foreach=True)


def _mean(xs: list[float]) -> float | None:
    return float(np.mean(xs)) if len(xs) else None


def train(config: MARLConfig, make_env: Callable[[], Any] | None = None,
          schedule: SchedulesArg = None) -> MARLTrainer:
    """Build a trainer from ``config``, train it to its budget, and return it."""
    trainer = MARLTrainer(config, make_env, schedule)
    try:
        trainer.train()
    finally:
        trainer.close()
    return trainer
