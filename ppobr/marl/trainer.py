"""Multi-agent PPO (IPPO / MAPPO) over a PettingZoo Parallel env, one clipping threshold per agent.

One iteration, as in :meth:`MARLTrainer.iterate`:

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
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from ppobr.checkpoint import (
    CheckpointError,
    load_checkpoint,
    numpy_rng_from_json,
    numpy_rng_to_json,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from ppobr.gae import compute_gae
from ppobr.losses import clipped_surrogate, masked_mean, value_loss
from ppobr.marl.config import RESUME_IGNORED, MARLConfig
from ppobr.marl.envs import (EnvSpec, check_parallel_api, describe_env, load_env_factory,
                             resolve_env_path, same_env_family)
from ppobr.marl.networks import ActorCritic, ValueNorm
from ppobr.marl.vecenv import MultiAgentVecEnv, VecStep
from ppobr.runlog import MetricsLogger, RunDir
from ppobr.schedules import EpsilonSchedule, TrainingSignals, schedule_from_state

__all__ = ["MARLTrainer", "train"]

# metrics that depend on the wall clock, so they differ between otherwise identical runs
TIMING_KEYS = ("time_s", "steps_per_second", "schedule_time_s")


class MARLTrainer:
    """Owns the env copies, the networks, the optimiser and the schedules of one run."""

    def __init__(self, config: MARLConfig, make_env: Callable[[], Any] | None = None) -> None:
        torch.set_num_threads(1)  # small MLPs: thread hand-offs cost more than they save
        self.cfg = cfg = replace(config, env=self._resolved_env(config))
        self.make_env = make_env or load_env_factory(cfg.env, cfg.env_kwargs_dict())
        probe = self.make_env()
        try:
            self.spec: EnvSpec = describe_env(probe)
        finally:
            probe.close()
        if cfg.check_env:
            check_parallel_api(self.make_env)
        torch.manual_seed(cfg.seed)
        self.np_rng = np.random.default_rng(cfg.seed)  # minibatch order
        A = self.spec.num_agents
        self.centralized = cfg.algo == "mappo"
        self.vec = MultiAgentVecEnv(self.make_env, cfg.num_envs, self.spec, seed=cfg.seed + 1,
                                    with_state=self.centralized,
                                    fresh_env_per_episode=cfg.fresh_env_per_episode,
                                    lean_aec_step=cfg.lean_aec_step)
        self.agent = ActorCritic(self.spec, centralized=self.centralized,
                                 share=cfg.share_parameters, hidden=cfg.hidden_size)
        self.optimizer = torch.optim.Adam(self.agent.parameters(), lr=cfg.learning_rate, eps=1e-5)
        self.value_norm = ValueNorm(A, shared=cfg.share_parameters, enabled=cfg.value_norm)
        n_sched = A if cfg.per_agent else 1
        self.schedules: list[EpsilonSchedule] = [cfg.build_schedule() for _ in range(n_sched)]
        self.iteration = 0
        self.global_step = 0
        self.elapsed = 0.0  # wall seconds of earlier sessions of this run (resume)
        self.last_diag: dict[str, float | None] = {"approx_kl": None, "clip_fraction": None}
        self.recent_returns: deque[float] = deque(maxlen=100)  # team means of recent episodes
        self.run_dir = RunDir(cfg.run_dir) if cfg.run_dir else None
        resumed = False
        if cfg.resume:
            assert self.run_dir is not None
            self._load(self.run_dir)
            resumed = True
        else:
            self.current = self.vec.reset()
            if self.run_dir is not None:
                self.run_dir.write_config(self.config_record())
        self.logger: MetricsLogger | None = None
        if self.run_dir is not None:
            self.logger = MetricsLogger(
                self.run_dir, total_steps=cfg.num_iterations * cfg.batch_steps,
                resume_iteration=self.iteration if resumed else None,
                resume_step=self.global_step, tensorboard=cfg.tensorboard, progress=cfg.progress)

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _resolved_env(cfg: MARLConfig) -> str:
        """The versioned env the run uses: on resume, the one it was started with."""
        if cfg.resume and cfg.run_dir and RunDir(cfg.run_dir).config_path.is_file():
            saved = RunDir(cfg.run_dir).read_config().get("env")
            # `--env mpe2.simple_spread --resume` continues on the version the run began with,
            # even if a newer one has been installed since
            if isinstance(saved, str) and (saved == cfg.env or same_env_family(cfg.env, saved)):
                return saved
        return resolve_env_path(cfg.env)

    def config_record(self) -> dict[str, Any]:
        rec = self.cfg.to_dict()
        rec["agents"] = list(self.spec.agents)
        return rec

    def epsilons(self) -> torch.Tensor:
        """[A] the threshold each agent's samples are clipped with this iteration."""
        vals = [s.value for s in self.schedules]
        if len(vals) == 1:
            vals = vals * self.spec.num_agents
        return torch.tensor(vals, dtype=torch.float32)

    def _critic_in(self, obs: torch.Tensor, state: torch.Tensor | None) -> torch.Tensor:
        return self.agent.critic_input(obs, state)

    @staticmethod
    def _tensor(x: np.ndarray | None) -> torch.Tensor | None:
        return None if x is None else torch.from_numpy(x)

    # ------------------------------------------------------------------ one iteration
    def iterate(self) -> dict[str, Any]:
        cfg, spec, agent = self.cfg, self.spec, self.agent
        T, E, A = cfg.num_steps, cfg.num_envs, spec.num_agents
        t_start = time.perf_counter()
        if cfg.anneal_lr:
            frac = 1.0 - self.iteration / cfg.num_iterations
            self.optimizer.param_groups[0]["lr"] = frac * cfg.learning_rate

        # ---- 1. collect
        obs_buf = torch.zeros(T, E, A, spec.max_obs_dim)
        state_buf = torch.zeros(T, E, spec.critic_state_dim) if self.centralized else None
        act_shape = (T, E, A) if spec.discrete else (T, E, A, spec.max_action_dim)
        act_buf = torch.zeros(act_shape, dtype=torch.long if spec.discrete else torch.float32)
        logp_buf, ent_buf, vnorm_buf = (torch.zeros(T, E, A) for _ in range(3))
        alive_buf = torch.zeros(T, E, A, dtype=torch.bool)
        rew_buf = torch.zeros(T, E, A)
        term_buf = torch.zeros(T, E, A, dtype=torch.bool)
        trunc_buf = torch.zeros(T, E, A, dtype=torch.bool)
        boot_buf = torch.zeros(T, E, A)  # V(final obs) of truncated agents
        episodes = []
        cur: VecStep = self.current
        for t in range(T):
            obs = torch.from_numpy(cur.obs)
            state = self._tensor(cur.state)
            with torch.no_grad():
                action, logp, ent = agent.act(obs)
                vnorm = agent.value(self._critic_in(obs, state))
            obs_buf[t], act_buf[t], logp_buf[t], ent_buf[t], vnorm_buf[t] = obs, action, logp, ent, vnorm
            if state_buf is not None:
                state_buf[t] = state
            alive_buf[t] = torch.from_numpy(cur.alive)
            cur = self.vec.step(action.numpy())
            rew_buf[t] = torch.from_numpy(cur.reward)
            term_buf[t] = torch.from_numpy(cur.terminated)
            trunc_buf[t] = torch.from_numpy(cur.truncated)
            if cur.truncated.any():
                # bootstrap from what the truncated step reached, not the reset observation
                fstate = None
                if self.centralized:
                    fstate = torch.from_numpy(np.where(cur.reset_mask[:, None], cur.final_state, cur.state))
                with torch.no_grad():
                    fv = agent.value(self._critic_in(torch.from_numpy(cur.final_obs), fstate))
                boot_buf[t] = self.value_norm.denormalize(fv) * trunc_buf[t]
            episodes.extend(cur.episodes)
        self.current = cur
        self.global_step += T * E
        with torch.no_grad():
            last_v = agent.value(self._critic_in(torch.from_numpy(cur.obs), self._tensor(cur.state)))

        # ---- 2. schedules: each agent's own entropy and returns
        alive_f = alive_buf.float()
        agent_steps = alive_f.sum((0, 1))  # [A]
        ent_agent = (ent_buf * alive_f).sum((0, 1)) / agent_steps.clamp(min=1)
        t_sched = time.perf_counter()
        progress = self.iteration / cfg.num_iterations
        returns_by_agent = {a: [ep.returns[a] for ep in episodes if a in ep.returns] for a in spec.agents}
        if cfg.per_agent:
            for i, a in enumerate(spec.agents):
                if agent_steps[i] == 0:
                    continue  # absent for the whole rollout: it keeps its threshold
                self.schedules[i].update(TrainingSignals(
                    iteration=self.iteration, progress=progress, entropy=float(ent_agent[i]),
                    max_entropy=spec.max_entropy(i), action_dims=spec.action_dims[i],
                    episode_returns=tuple(returns_by_agent[a]), **self.last_diag))
        else:
            team_ent = float((ent_buf * alive_f).sum() / alive_f.sum().clamp(min=1))
            self.schedules[0].update(TrainingSignals(
                iteration=self.iteration, progress=progress, entropy=team_ent,
                max_entropy=math.log(spec.max_action_dim) if spec.discrete else None,
                action_dims=spec.max_action_dim,
                episode_returns=tuple(ep.team_mean for ep in episodes), **self.last_diag))
        eps = self.epsilons()
        sched_s = time.perf_counter() - t_sched  # the schedules' own cost, timed inside the run

        # ---- 3. advantages (in return units; the critic works in normalised units)
        values = self.value_norm.denormalize(vnorm_buf) * alive_f
        next_values = torch.cat([values[1:], self.value_norm.denormalize(last_v).unsqueeze(0)])
        next_values = torch.where(trunc_buf, boot_buf, next_values)
        dead_or_term = term_buf | ~alive_buf  # a dead step ends the recursion like a terminal
        adv, ret = compute_gae(rew_buf, values, next_values, dead_or_term, trunc_buf,
                               cfg.gamma, cfg.gae_lambda)
        self.value_norm.update(ret, alive_buf)
        ret_norm = self.value_norm.normalize(ret)

        # ---- 4. epochs x minibatches
        B = T * E
        b_obs = obs_buf.reshape(B, A, -1)
        b_state = state_buf.reshape(B, -1) if state_buf is not None else None
        b_act = act_buf.reshape(B, A, *act_buf.shape[3:])
        b_logp, b_adv, b_ret, b_oldv = (x.reshape(B, A) for x in (logp_buf, adv, ret_norm, vnorm_buf))
        b_alive = alive_buf.reshape(B, A)
        mb_size = B // cfg.num_minibatches
        stats: dict[str, list[float]] = {k: [] for k in ("policy_loss", "value_loss", "entropy_loss",
                                                          "approx_kl", "clip_fraction")}
        for _ in range(cfg.update_epochs):
            perm = torch.from_numpy(self.np_rng.permutation(B))
            for start in range(0, mb_size * cfg.num_minibatches, mb_size):
                idx = perm[start:start + mb_size]
                mask = b_alive[idx]
                if not mask.any():
                    continue
                new_logp, new_ent = agent.evaluate_actions(b_obs[idx], b_act[idx])
                new_v = agent.value(self._critic_in(b_obs[idx], None if b_state is None else b_state[idx]))
                mb_adv = b_adv[idx]
                if cfg.norm_adv:
                    mean = masked_mean(mb_adv, mask)
                    std = masked_mean((mb_adv - mean) ** 2, mask).sqrt()
                    mb_adv = (mb_adv - mean) / (std + 1e-8)
                pg = clipped_surrogate(new_logp, b_logp[idx], mb_adv, eps, mask=mask)
                v_loss = value_loss(new_v, b_ret[idx], b_oldv[idx],
                                    clip=cfg.clip_coef if cfg.clip_vloss else None, mask=mask)
                ent_loss = masked_mean(new_ent, mask)
                loss = pg.loss - cfg.ent_coef * ent_loss + cfg.vf_coef * v_loss
                self.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                for k, v in (("policy_loss", pg.loss), ("value_loss", v_loss), ("entropy_loss", ent_loss),
                             ("approx_kl", pg.approx_kl), ("clip_fraction", pg.clip_fraction)):
                    stats[k].append(float(v.detach()))
        self.iteration += 1
        self.last_diag = {"approx_kl": _mean(stats["approx_kl"]), "clip_fraction": _mean(stats["clip_fraction"])}

        # ---- 5. the metrics row
        self.recent_returns.extend(ep.team_mean for ep in episodes)
        live_ret, live_val = ret[alive_buf], values[alive_buf]
        var_ret = float(live_ret.var()) if live_ret.numel() > 1 else float("nan")
        explained = float("nan") if not var_ret > 0 else 1.0 - float((live_ret - live_val).var()) / var_ret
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
            "epsilon": float(eps.mean()),
            "learning_rate": self.optimizer.param_groups[0]["lr"],
            "policy_loss": _mean(stats["policy_loss"]),
            "value_loss": _mean(stats["value_loss"]),
            "entropy_loss": _mean(stats["entropy_loss"]),
            "approx_kl": self.last_diag["approx_kl"],
            "clip_fraction": self.last_diag["clip_fraction"],
            "explained_variance": explained,
        }
        for name, sched in zip(spec.agents if cfg.per_agent else ("",), self.schedules):
            for k in ("phi", "rho"):  # PPO-BR's two signals, to see why a threshold moved
                if hasattr(sched, k):
                    row[f"epsilon_{k}/{name}" if name else f"epsilon_{k}"] = float(getattr(sched, k))
        for i, a in enumerate(spec.agents):
            row[f"epsilon/{a}"] = float(eps[i])
            row[f"entropy/{a}"] = float(ent_agent[i]) if agent_steps[i] > 0 else None
            row[f"episode_return_mean/{a}"] = _mean(returns_by_agent[a])
        return row

    # ------------------------------------------------------------------ the loop
    def train(self, max_iterations: int | None = None) -> list[dict[str, Any]]:
        """Run to the budget (or ``max_iterations`` more iterations); return the metrics rows."""
        rows = []
        stop = self.cfg.num_iterations
        if max_iterations is not None:
            stop = min(stop, self.iteration + max_iterations)
        try:
            while self.iteration < stop:
                row = self.iterate()
                rows.append(row)
                if self.logger is not None:
                    self.logger.log(row)
                    done = self.iteration == self.cfg.num_iterations
                    if self.iteration % self.cfg.checkpoint_interval == 0 or done or self.iteration == stop:
                        self.logger.sync()
                        self.save(self.run_dir.latest_checkpoint)
        finally:
            if self.logger is not None:
                self.logger.close()
                self.logger = None
        return rows

    def close(self) -> None:
        self.vec.close()

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        return {
            "kind": "marl",
            "config": self.config_record(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "elapsed": self.elapsed,
            "model": self.agent.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "schedules": [s.state_dict() for s in self.schedules],
            "last_diag": dict(self.last_diag),
            "recent_returns": list(self.recent_returns),
            "rng": rng_state(),
            "np_rng": numpy_rng_to_json(self.np_rng),
            "envs": self.vec.snapshot(),
        }

    def save(self, path) -> None:
        save_checkpoint(path, self.state())

    def _load(self, run_dir: RunDir) -> None:
        run_dir.check_resume_config(self.config_record(), ignore=RESUME_IGNORED)
        ck = load_checkpoint(run_dir.latest_checkpoint)
        if ck.get("kind") != "marl":
            raise CheckpointError(f"{run_dir.latest_checkpoint} is not a multi-agent checkpoint")
        self.agent.load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.value_norm.load_state_dict(ck["value_norm"])
        if len(ck["schedules"]) != len(self.schedules):
            raise CheckpointError("checkpoint has a different number of schedules than this config")
        self.schedules = [schedule_from_state(s) for s in ck["schedules"]]
        self.iteration = int(ck["iteration"])
        self.global_step = int(ck["global_step"])
        self.elapsed = float(ck["elapsed"])
        self.last_diag = dict(ck["last_diag"])
        self.recent_returns = deque((float(x) for x in ck["recent_returns"]), maxlen=100)
        self.np_rng = numpy_rng_from_json(ck["np_rng"])
        self.current = self.vec.restore(ck["envs"])
        set_rng_state(ck["rng"])  # last: replaying the envs must not disturb it


def _mean(xs: list[float]) -> float | None:
    return float(np.mean(xs)) if len(xs) else None


def train(config: MARLConfig, make_env: Callable[[], Any] | None = None) -> MARLTrainer:
    """Build a trainer from ``config``, train it to its budget, and return it."""
    trainer = MARLTrainer(config, make_env)
    try:
        trainer.train()
    finally:
        trainer.close()
    return trainer
