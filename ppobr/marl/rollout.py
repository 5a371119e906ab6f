"""The multi-agent rollout's buffers, and the rollout of the space path (:mod:`ppobr.marl.spaces`).

:class:`Rollout` is what both paths hand to :meth:`ppobr.marl.trainer.MARLTrainer.prepare`.
:class:`SpacesMixin` is the trainer's side of the space path: building the groups and the
packed env, the torch rollout (masks checked every step, each agent's recurrent state carried
and reset at its episode starts and after its death), the sequence layout of the update's batch
under ``--policy lstm``, and the recurrent state in checkpoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ppobr.checkpoint import CheckpointError
from ppobr.env_sources import EnvSourceError, load_callable
from ppobr.marl.envs import EnvSpec, _state_dim, describe_env
from ppobr.marl.groups import GroupedActorCritic
from ppobr.marl.spaces import (
    PackedFactory,
    check_group_masks,
    flat_spaces,
    is_image_group,
    space_groups,
    spaces_spec,
    state_space,
)
from ppobr.marl.vecenv import VecStep
from ppobr.runlog import RunDir
from ppobr.spaces import PolicyProtocolError

__all__ = ["Rollout", "SpacesMixin", "POLICIES", "describe_for", "recorded_policy", "load_policy_fn",
           "lstm_refusals"]

POLICIES = ("auto", "mlp", "cnn", "lstm")
"""``ppobr train-marl --policy``: auto picks from the spaces; mlp and cnn assert which; lstm."""


@dataclass
class Rollout:
    """One iteration's rollout: ``[T, E, A, ...]`` tensors in ``possible_agents`` order."""

    obs: torch.Tensor
    state: torch.Tensor | None
    act: torch.Tensor
    logp: torch.Tensor
    ent: torch.Tensor
    value_norm: torch.Tensor
    """V(obs) in the critic's normalised units."""
    rew: torch.Tensor
    alive: torch.Tensor
    term: torch.Tensor
    trunc: torch.Tensor
    reset: torch.Tensor
    """[T, E]: the copy's episode ended at this step."""
    boot_all: torch.Tensor
    """V(final obs) of every agent where a copy truncated (return units)."""
    boot: torch.Tensor
    """The same, of the truncated agents alone."""
    last_value: torch.Tensor
    episodes: list[Any]
    starts: torch.Tensor | None = None
    """[T, E, A] (``--policy lstm``): the agent's recurrent state was reset before this step."""
    rstate0: torch.Tensor | None = None
    """[E, A, 2, 2, H] (``--policy lstm``): every agent's state at the rollout's start."""
    max_entropy: list[tuple[float, int] | None] = field(default_factory=list)
    """Space path: per agent, (sum over its alive states of its largest entropy, how many)."""


def describe_for(probe: Any, cfg: Any, user_policy: bool = False) -> tuple[EnvSpec, list | None]:
    """The spec of the env as the trainer steps it, and its space groups (None: the fast path,
    flat Box observations with Discrete or Box actions and a built-in MLP). ``user_policy``: a
    ``policy=`` factory builds each group's network (always the space path, no agent id)."""
    if cfg.policy not in POLICIES:
        raise ValueError(f"policy={cfg.policy!r} is invalid: choose one of {', '.join(POLICIES)}")
    if user_policy and cfg.policy != "auto":
        raise ValueError(f"a policy= factory builds the networks itself; --policy {cfg.policy} cannot apply to it "
                         "(a recurrent module is not part of the protocol): leave --policy at auto")
    if flat_spaces(probe) and cfg.policy in ("auto", "mlp") and cfg.obs_keys is None and not user_policy:
        return describe_env(probe), None
    groups = space_groups(probe, cfg.share_parameters, cfg.obs_keys, agent_id=not user_policy)
    images = [g for g in groups if is_image_group(g)]
    if cfg.policy == "mlp" and images:
        raise ValueError(f"--policy mlp: agent {images[0].agents[0]!r} observes an image, which the CNN encodes; "
                         "use --policy auto (or cnn)")
    if cfg.policy == "cnn" and not images:
        raise ValueError("--policy cnn: no agent observes an image (a uint8 Box with bounds 0..255); use --policy auto")
    return spaces_spec(probe, groups, _state_dim(probe)), groups


class SpacesMixin:
    """The trainer's space path (see the module docstring); ``self.groups`` is None on the fast path."""

    groups: list | None
    recurrent: bool = False
    policy_factory: Any = None

    def _spaces_setup(self, probe: Any) -> None:
        """After :func:`describe_for`: the packed env factory and the network's settings."""
        cfg = self.cfg
        self.recurrent = cfg.policy == "lstm"
        self._state_space = state_space(probe, self.spec.state_dim)
        self.raw_make_env = self.make_env
        self.make_env = PackedFactory(self.raw_make_env, self.groups, cfg.lean_aec_step)

    def _spaces_network(self) -> GroupedActorCritic:
        cfg = self.cfg
        net = GroupedActorCritic(self.groups, self.spec.num_agents, centralized=self.centralized,
                                 state_space=self._state_space, hidden=cfg.hidden_size, recurrent=self.recurrent,
                                 lstm_hidden=cfg.lstm_hidden, factory=self.policy_factory)
        if self.recurrent:
            self.rstate = net.initial_state(cfg.num_envs)
            self.starts = np.ones((cfg.num_envs, self.spec.num_agents), bool)
        return net

    def value_groups(self) -> list[int] | None:
        """The value normaliser's statistic of each agent: one per space group when shared."""
        if self.groups is None or not self.cfg.share_parameters:
            return None
        of = {c: g.index for g in self.groups for c in g.columns}
        return [of[i] for i in range(self.spec.num_agents)]

    def collect_spaces(self) -> Rollout:
        """``num_steps`` lock-step steps with the torch networks of the space groups."""
        cfg, spec, net = self.cfg, self.spec, self.agent
        T, E, A = cfg.num_steps, cfg.num_envs, spec.num_agents
        obs_buf = np.zeros((T, E, A, spec.max_obs_dim), np.dtype(spec.obs_dtype))
        state_buf = np.zeros((T, E, spec.critic_state_dim), np.float32) if self.centralized else None
        act_buf = np.zeros((T, E, A, net.max_width), np.float32)
        logp_buf, ent_buf, vnorm_buf, rew_buf = (np.zeros((T, E, A), np.float32) for _ in range(4))
        alive_buf, term_buf, trunc_buf = (np.zeros((T, E, A), bool) for _ in range(3))
        boot_norm = np.zeros((T, E, A), np.float32)
        any_trunc = np.zeros(T, bool)
        reset_buf = np.zeros((T, E), bool)
        starts_buf = np.zeros((T, E, A), bool) if self.recurrent else None
        rstate0 = self.rstate.clone() if self.recurrent else None
        episodes = []
        cur: VecStep = self.current
        tensor = torch.from_numpy

        def state_of(x):
            return None if x is None else tensor(np.ascontiguousarray(x, np.float32))

        for t in range(T):
            check_group_masks(self.groups, cur.obs, cur.alive, spec.agents)
            starts = None
            if self.recurrent:
                starts_buf[t] = self.starts
                starts = tensor(self.starts)
            action, lp, ent, v, new = net.step(tensor(cur.obs), state_of(cur.state), self.rstate if self.recurrent
                                               else None, starts)
            if self.recurrent:
                self.rstate = new
            act_buf[t], logp_buf[t], ent_buf[t], vnorm_buf[t] = action.numpy(), lp.numpy(), ent.numpy(), v.numpy()
            obs_buf[t], alive_buf[t] = cur.obs, cur.alive
            if state_buf is not None:
                state_buf[t] = cur.state
            cur = self.vec.step(act_buf[t])
            rew_buf[t], term_buf[t], trunc_buf[t] = cur.reward, cur.terminated, cur.truncated
            if cur.truncated.any():
                fstate = None
                if self.centralized:
                    fstate = np.where(cur.reset_mask[:, None], cur.final_state, cur.state)
                # the state that read this step's observation reads the final one (not kept)
                keep = None if not self.recurrent else torch.zeros(E, A, dtype=torch.bool)
                boot_norm[t] = net.value(tensor(cur.final_obs), state_of(fstate),
                                         self.rstate if self.recurrent else None, keep).numpy()
                any_trunc[t] = True
            if cur.reset_mask is not None:
                reset_buf[t] = cur.reset_mask
            if self.recurrent:  # memory ends with the episode, and with the agent's death
                self.starts = ~alive_buf[t] | (cur.reset_mask[:, None] if cur.reset_mask is not None else False)
            episodes.extend(cur.episodes)
        self.current = cur
        self.global_step += T * E
        last_v = net.value(tensor(cur.obs), state_of(cur.state), self.rstate if self.recurrent else None,
                           tensor(self.starts) if self.recurrent else None).to(torch.float32)
        alive_t, trunc_t = tensor(alive_buf), tensor(trunc_buf)
        boot_all = torch.where(tensor(any_trunc)[:, None, None],
                               self.value_norm.denormalize(tensor(boot_norm)), 0.0)
        return Rollout(tensor(obs_buf), state_of(state_buf) if state_buf is not None else None, tensor(act_buf),
                       tensor(logp_buf), tensor(ent_buf), tensor(vnorm_buf), tensor(rew_buf), alive_t,
                       tensor(term_buf), trunc_t, tensor(reset_buf), boot_all, boot_all * trunc_t, last_v, episodes,
                       starts=None if starts_buf is None else tensor(starts_buf), rstate0=rstate0,
                       max_entropy=net.max_entropies(obs_buf.reshape(T * E, A, -1), alive_buf.reshape(T * E, A)))

    def sequence_batch(self, batch: dict[str, torch.Tensor], ro: Rollout) -> dict[str, torch.Tensor]:
        """``--policy lstm``: the batch as whole env sequences, ``[E, T, A, ...]``, with each
        step's reset flags and every agent's state at the rollout's start."""
        T, E = self.cfg.num_steps, self.cfg.num_envs
        out = {k: v.reshape(T, E, *v.shape[1:]).transpose(0, 1).contiguous() for k, v in batch.items()}
        out["start"] = ro.starts.transpose(0, 1).contiguous()
        out["rstate"] = ro.rstate0
        return out

    def agent_max_entropy(self, ro: Rollout, i: int) -> float | None:
        """Agent ``i``'s PPO-BR entropy normaliser: the mean over its states of its largest entropy."""
        m = ro.max_entropy[i]
        return None if m is None or m[1] == 0 else m[0] / m[1]

    def team_max_entropy(self, ro: Rollout) -> float | None:
        if any(m is None for m in ro.max_entropy):
            return None
        k = sum(m[1] for m in ro.max_entropy)
        return sum(m[0] for m in ro.max_entropy) / k if k else None

    def per_agent(self, values: list[float] | None, batch: dict[str, torch.Tensor]) -> list[float] | None:
        """A per-sample diagnostic of the sequence batch (``[T * A]``, time-major) as one value per
        agent, weighted by each agent's alive steps."""
        if values is None or not self.recurrent:
            return values
        A = self.spec.num_agents
        v = torch.tensor(values).reshape(-1, A)
        w = batch["mask"].float().sum(0) if "mask" in batch else torch.ones_like(v)
        return ((v * w).sum(0) / w.sum(0).clamp(min=1)).tolist()

    def recurrent_state(self) -> dict[str, Any]:
        if not self.recurrent:
            return {}
        return {"rstate": self.rstate.clone(), "starts": torch.from_numpy(self.starts.copy())}

    def load_recurrent_state(self, extra: dict[str, Any]) -> None:
        if not self.recurrent:
            return
        if extra.get("rstate") is None:
            raise CheckpointError("the checkpoint has no LSTM state, but this run uses --policy lstm")
        self.rstate = extra["rstate"].clone()
        self.starts = extra["starts"].numpy().astype(bool)


def load_policy_fn(path: str) -> Any:
    """The ``policy=`` factory a run's config.json records by its ``module:function`` path."""
    try:
        return load_callable(path)
    except EnvSourceError:
        raise PolicyProtocolError(f"the run was trained with the policy= factory {path}, which does not import "
                                  "here; pass the same factory again from Python (policy=...)") from None


def recorded_policy(cfg: Any, policy: Any) -> Any:
    """This run's ``policy=`` factory: the one given, or on resume the one its config.json records."""
    if policy is not None:
        if not callable(policy):
            raise PolicyProtocolError(f"policy= must be a factory (observation_space, action_space) -> "
                                      f"torch.nn.Module; got a {type(policy).__name__}")
        return policy
    if cfg.resume and cfg.run_dir and RunDir(cfg.run_dir).config_path.is_file():
        path = RunDir(cfg.run_dir).read_config().get("policy_fn")
        if path:
            return load_policy_fn(path)
    return None


def lstm_refusals(cfg: Any) -> None:
    """What ``--policy lstm`` cannot honour, each one line naming the option."""
    if cfg.policy != "lstm":
        return
    if cfg.compile:
        raise ValueError("--policy lstm cannot honour --compile (the LSTM unrolls step by step); drop --compile")
    if cfg.num_envs % cfg.num_minibatches:
        raise ValueError(f"with --policy lstm a minibatch is whole env sequences, so num_minibatches="
                         f"{cfg.num_minibatches} must divide num_envs={cfg.num_envs}")

