"""Evaluating a trained multi-agent run: ``ppobr evaluate RUN_DIR`` dispatches here.

The policy is rebuilt from the run's ``config.json`` and ``checkpoints/latest.pt`` (loaded as
data only), and played for a number of episodes on a fresh env copy, each reset with
``seed + episode``. The result is the team's mean per-agent return and each agent's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppobr.checkpoint import CheckpointError, load_checkpoint, upgrade_checkpoint
from ppobr.devices import resolve_device
from ppobr.marl.config import MARLConfig
from ppobr.marl.envs import factory_env, load_env_factory
from ppobr.marl.groups import GroupedActorCritic
from ppobr.marl.networks import ActorCritic
from ppobr.marl.rollout import describe_for, load_policy_fn
from ppobr.marl.spaces import state_space
from ppobr.runlog import RunDir

__all__ = ["MARLPolicy", "SpacesMARLPolicy", "load_policy", "evaluate_policy", "evaluate_run"]


class MARLPolicy:
    """A trained actor that maps a Parallel env's observation dict to an action dict."""

    def __init__(self, agent: ActorCritic) -> None:
        self.agent = agent.eval()
        self.spec = agent.spec
        self.index = {a: i for i, a in enumerate(self.spec.agents)}

    def act(self, observations: dict[str, Any], deterministic: bool = True) -> dict[str, Any]:
        spec = self.spec
        obs = torch.zeros(1, spec.num_agents, spec.max_obs_dim)
        for a, o in observations.items():
            i = self.index[a]
            obs[0, i, : spec.obs_dims[i]] = torch.as_tensor(np.asarray(o, np.float32).reshape(-1))
        with torch.no_grad():
            action, _, _ = self.agent.act(obs.to(self.agent.action_valid.device), deterministic=deterministic)
        action = action.cpu()
        out: dict[str, Any] = {}
        for a in observations:
            i = self.index[a]
            if spec.discrete:
                out[a] = int(action[0, i])
            else:
                d = spec.action_dims[i]
                out[a] = np.clip(action[0, i, :d].numpy(), spec.action_low[i], spec.action_high[i]).astype(np.float32)
        return out


class SpacesMARLPolicy:
    """The actors of a run on the space path (:mod:`ppobr.marl.spaces`): each agent's raw
    observation packed by its group, its action turned back into the env's; a recurrent
    policy carries every agent's state, which :meth:`reset` clears (call it at each episode)."""

    def __init__(self, net: GroupedActorCritic, spec: Any) -> None:
        self.net, self.spec = net.eval(), spec
        self.of = {a: (g, k) for g in net.groups for k, a in enumerate(g.agents)}
        self.index = {a: i for i, a in enumerate(spec.agents)}
        self.reset()

    def reset(self) -> None:
        self.rstate = self.net.initial_state(1) if self.net.recurrent else None
        self.starts = torch.ones(1, self.spec.num_agents, dtype=torch.bool)

    def act(self, observations: dict[str, Any], deterministic: bool = True) -> dict[str, Any]:
        spec = self.spec
        obs = np.zeros((1, spec.num_agents, spec.max_obs_dim), np.dtype(spec.obs_dtype))
        alive = torch.zeros(1, spec.num_agents, dtype=torch.bool)
        for a, o in observations.items():
            g, k = self.of[a]
            obs[0, self.index[a], : g.size] = g.pack(o, k)
            alive[0, self.index[a]] = True
        state = torch.zeros(1, spec.critic_state_dim) if self.net.centralized else None
        action, _, _, _, new = self.net.step(torch.from_numpy(obs), state, self.rstate, self.starts, deterministic)
        if self.rstate is not None:
            self.rstate, self.starts = new, ~alive
        return {a: self.of[a][0].env_action(action[0, self.index[a]].numpy()) for a in observations}


def _env_builder(cfg: MARLConfig, kwargs: dict[str, Any], env_fn: Callable[..., Any] | None):
    """What builds the run's env: the recorded module path (a factory's ``module:function``
    included), or ``env_fn``, the factory of a run whose own has no importable path."""
    return factory_env(env_fn, kwargs)[1] if env_fn is not None else load_env_factory(cfg.env, kwargs)


def load_policy(run_dir: str | Path, device: str = "auto", env_fn: Callable[..., Any] | None = None,
                policy: Callable[..., Any] | None = None) -> tuple[MARLPolicy | SpacesMARLPolicy, MARLConfig]:
    """The actor of the run's latest checkpoint (on ``device``; ``auto``: the CPU), and the run's
    config; ``env_fn``: the factory the run was trained with, where its path does not import;
    ``policy``: the same for a run trained with a ``policy=`` factory (config.json's ``policy_fn``)."""
    rd = RunDir(run_dir)
    data = rd.read_config()
    if data.get("kind") != "marl":
        raise ValueError(f"{run_dir} is not a multi-agent run (config kind {data.get('kind')!r})")
    cfg = MARLConfig.from_dict({**data, "resume": False})
    ck = upgrade_checkpoint(load_checkpoint(rd.latest_checkpoint))
    if ck.get("kind") != "marl":
        raise CheckpointError(f"{rd.latest_checkpoint} is not a multi-agent checkpoint")
    factory = policy or (load_policy_fn(data["policy_fn"]) if data.get("policy_fn") else None)
    env = _env_builder(cfg, cfg.env_kwargs_dict(), env_fn)()
    try:
        spec, groups = describe_for(env, cfg, factory is not None)
        states = state_space(env, spec.state_dim)
    finally:
        env.close()
    if list(spec.agents) != list(data.get("agents", spec.agents)):
        raise ValueError(f"the env's agents {list(spec.agents)} differ from the run's {data.get('agents')}")
    if groups is not None:
        agent = GroupedActorCritic(groups, spec.num_agents, centralized=cfg.algo == "mappo", state_space=states,
                                   hidden=cfg.hidden_size, recurrent=cfg.policy == "lstm", lstm_hidden=cfg.lstm_hidden,
                                   factory=factory)
    else:
        agent = ActorCritic(spec, centralized=cfg.algo == "mappo", share=cfg.share_parameters,
                            hidden=cfg.hidden_size)
    try:
        agent.load_state_dict(ck["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{rd.latest_checkpoint} does not match the run's config ({exc})") from None
    if groups is not None:
        return SpacesMARLPolicy(agent.to(resolve_device(device, wants_accelerator=False)), spec), cfg
    return MARLPolicy(agent.to(resolve_device(device, wants_accelerator=False))), cfg


def evaluate_policy(policy: MARLPolicy | SpacesMARLPolicy, make_env, episodes: int, seed: int,
                    deterministic: bool = True, video: str | None = None) -> dict[str, Any]:
    """Play ``episodes`` episodes; return team and per-agent mean returns."""
    agents = policy.spec.agents
    per_agent: dict[str, list[float]] = {a: [] for a in agents}
    team, lengths = [], []
    env = make_env()
    frames: list[np.ndarray] = []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            if hasattr(policy, "reset"):  # a recurrent policy's memory starts with the episode
                policy.reset()
            ret = {a: 0.0 for a in env.agents}
            steps = 0
            while env.agents:
                actions = policy.act({a: obs[a] for a in env.agents}, deterministic=deterministic)
                obs, rew, _, _, _ = env.step(actions)
                for a, r in rew.items():
                    ret[a] = ret.get(a, 0.0) + float(r)
                steps += 1
                if video is not None and ep == 0:
                    frames.append(np.asarray(env.render()))
            for a, r in ret.items():
                per_agent[a].append(r)
            team.append(float(np.mean(list(ret.values()))))
            lengths.append(steps)
    finally:
        env.close()
    if video is not None:
        _write_video(frames, Path(video))
    result: dict[str, Any] = {
        "episodes": episodes,
        "mean_return": float(np.mean(team)),
        "std_return": float(np.std(team)),
        "mean_length": float(np.mean(lengths)),
        "deterministic": deterministic,
    }
    for a in agents:
        result[f"mean_return/{a}"] = float(np.mean(per_agent[a])) if per_agent[a] else math.nan
    return result


def _write_video(frames: list[np.ndarray], directory: Path) -> None:
    try:
        from gymnasium.utils.save_video import save_video
    except ImportError as exc:  # pragma: no cover
        raise ImportError(f"writing a video needs gymnasium's save_video ({exc})") from None
    directory.mkdir(parents=True, exist_ok=True)
    try:
        save_video(frames, str(directory), fps=15, name_prefix="marl-episode")
    except ImportError as exc:
        raise ImportError(f"writing a video needs moviepy ({exc}); pip install moviepy") from None


def evaluate_run(run_dir: str, episodes: int = 10, video: str | None = None, seed: int = 10_000,
                 deterministic: bool = True, device: str = "auto",
                 env_fn: Callable[..., Any] | None = None, policy: Callable[..., Any] | None = None) -> dict[str, Any]:
    """``ppobr evaluate`` for runs whose config.json has ``"kind": "marl"`` (``env_fn``,
    ``policy``: see :func:`load_policy`)."""
    policy, cfg = load_policy(run_dir, device, env_fn, policy)
    kwargs = cfg.env_kwargs_dict()
    if video is not None:
        kwargs["render_mode"] = "rgb_array"
    make_env = _env_builder(cfg, kwargs, env_fn)
    result = evaluate_policy(policy, make_env, episodes, seed, deterministic, video)
    result["run_dir"] = str(run_dir)
    return result
