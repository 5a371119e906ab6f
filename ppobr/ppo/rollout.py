"""The single-agent rollout: ``num_steps`` lock-step steps of every env copy, into time-major
buffers (:class:`Rollout`), with whichever policy the run has: the numpy copy of the built-in
MLP, a torch network (the CNN, the networks built from other spaces, a user's module), or the
LSTM with each copy's state. :class:`RolloutMixin` is :class:`ppobr.ppo.trainer.PPOTrainer`'s
rollout, in three pieces (begin, step, end) so that a population steps its members in lockstep.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ppobr.ppo.networks import NumpyStackedPolicy, stackable

__all__ = ["Rollout", "RolloutMixin"]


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


class RolloutMixin:
    """The rollout of :class:`~ppobr.ppo.trainer.PPOTrainer` (it reads the trainer's envs,
    network, normalisers, env family (its observations' storage) and, for ``--policy lstm``,
    its state)."""

    def collect(self) -> tuple[Rollout, list[tuple[float, int]]]:
        # a diverging policy overflows numpy (exp of a huge log-std) before its loss turns NaN:
        # the finiteness checks below say so in one line, numpy's warnings would only add noise
        with np.errstate(over="ignore", invalid="ignore"):
            return self._collect()

    def _collect(self) -> tuple[Rollout, list[tuple[float, int]]]:
        policy = NumpyStackedPolicy([self.net]) if stackable(self.net) else None
        state = self.rollout_begin()
        for t in range(self.cfg.num_steps):
            if policy is not None:
                step = policy.step(self.next_obs[None], [self.rng])[0]
            elif self.recurrent:
                step = self._recurrent_step(state, t)
            else:
                with torch.no_grad():
                    a, lp, v, e = self.act_value(self.to_device(self.next_obs))
                step = (a.cpu().numpy(), lp.cpu().numpy(), v.cpu().numpy(), e.cpu().numpy())
            self.rollout_step(state, t, *step)
        if self.recurrent:
            with torch.no_grad():
                last = self.net.value_recurrent(self.to_device(self.next_obs), self.lstm_state.to(self.device),
                                                torch.from_numpy(self.episode_starts).to(self.device)).cpu().numpy()
        else:
            last = self._value(self.next_obs) if policy is None else policy.value(self.next_obs[None])[0]
        return self.rollout_end(state, last)

    # the rollout in three pieces, so that a population can step its members in lockstep with
    # one policy call for all of them
    def rollout_begin(self) -> tuple[Rollout, list[tuple[float, int]], list[float]]:
        cfg = self.cfg
        T, N = cfg.num_steps, cfg.num_envs
        layout, dist = self.plan.layout, self.plan.actions
        buf = Rollout(
            obs=np.zeros((T, N, *layout.store_shape), self.family.obs_dtype or layout.store_dtype),
            actions=np.zeros((T, N, *dist.store_shape), dist.store_dtype),
            logprobs=np.zeros((T, N), np.float32),
            values=np.zeros((T, N), np.float32),
            rewards=np.zeros((T, N), np.float32),
            terminated=np.zeros((T, N), bool),
            truncated=np.zeros((T, N), bool),
            next_values=np.zeros((T, N), np.float32),
        )
        if self.recurrent:  # the update replays each copy's sequence from the rollout's initial state
            buf.starts = np.zeros((T, N), bool)
            buf.state0 = self.lstm_state.clone()
        return buf, [], [0.0]

    def _recurrent_step(self, state, t: int):
        """The LSTM policy's rollout step: actions from each copy's state (reset where an
        episode starts), the state carried to the next step."""
        buf = state[0]
        buf.starts[t] = self.episode_starts
        with torch.no_grad():
            starts = torch.from_numpy(self.episode_starts).to(self.device)
            a, lp, v, e, new = self.net.act_value_recurrent(self.to_device(self.next_obs),
                                                            self.lstm_state.to(self.device), starts)
        self.lstm_state = new.cpu()
        return a.cpu().numpy(), lp.cpu().numpy(), v.cpu().numpy(), e.cpu().numpy()


    def rollout_send(self, actions: np.ndarray) -> None:
        """Start the envs' step with the policy's actions (a population starts every member's,
        so worker processes step them at once, then ends each with :meth:`rollout_step`)."""
        self.pool.step_async(self._env_actions(actions))

    def rollout_step(self, state, t: int, actions: np.ndarray, logp: np.ndarray, values: np.ndarray,
                     ent: np.ndarray, sent: bool = False) -> None:
        """Step the envs with the policy's output for observation ``self.next_obs`` (``sent``:
        :meth:`rollout_send` started the step already)."""
        buf, episodes, entropy_sum = state
        buf.obs[t] = self.next_obs
        entropy_sum[0] += float(ent.sum())
        if not sent:
            self.rollout_send(actions)
        res = self.pool.step_wait()
        done = res.terminated | res.truncated
        if self.recurrent:
            self.episode_starts = done.copy()
        self.next_obs = self._prep_obs(res.obs, update=True)
        rewards = res.rewards
        if not np.isfinite(rewards).all():
            raise self.diverged(f"{self.cfg.env} returned a non-finite reward {rewards}")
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
                buf.next_values[t, i] = self._final_value(self._prep_obs(np.asarray(final)[None]), i)
        episodes.extend(res.episodes)

    def rollout_end(self, state, last_values: np.ndarray) -> tuple[Rollout, list[tuple[float, int]]]:
        buf, episodes, entropy_sum = state
        # V(s_{t+1}): the next step's value, except where the step ended an episode (truncated:
        # the final obs's value, filled above; terminated: masked out by GAE)
        nv = np.concatenate([buf.values[1:], last_values[None].astype(np.float32)], 0)
        buf.next_values = np.where(buf.truncated, buf.next_values, nv)
        buf.entropy_sum = entropy_sum[0]
        return buf, episodes

    def _final_value(self, obs: np.ndarray, i: int) -> float:
        """V of a truncated episode's final observation (copy ``i``): for the LSTM, from the
        state the episode reached, before the reset."""
        if not self.recurrent:
            return float(self._value(obs)[0])
        with torch.no_grad():
            return float(self.net.value_recurrent(self.to_device(obs), self.lstm_state[:, i:i + 1].to(self.device),
                                                  torch.zeros(1, device=self.device))[0])

    def _value(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.net.value(self.to_device(obs)).cpu().numpy()
