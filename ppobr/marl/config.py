"""The multi-agent trainer's configuration: one dataclass, one docstring per field.

tyro turns it into the ``ppobr train-marl`` command line; ``__post_init__`` rejects bad values
at construction with a message that names the field and the fix.
"""

from __future__ import annotations

import contextvars
import json
import math
from dataclasses import asdict, dataclass
from typing import Any, Literal

__all__ = ["MARLConfig"]

# The CLI parses first and validates after, so that a bad value becomes ppobr's one-line
# `error:` (exit 2) rather than tyro's own error box: while this is set, __post_init__ waits.
_defer_validation: contextvars.ContextVar[bool] = contextvars.ContextVar("_defer_validation", default=False)


@dataclass
class MARLConfig:
    """Multi-agent PPO (IPPO / MAPPO) with PPO-BR clipping thresholds over a PettingZoo Parallel env."""

    env: str = "mpe2.simple_spread"
    """Import path of a module with ``parallel_env`` (e.g. ``mpe2.simple_spread``,
    ``pettingzoo.sisl.multiwalker``), or ``module:function`` returning a ParallelEnv."""
    env_kwargs: str = "{}"
    """Keyword arguments for the env constructor, as a JSON object string (e.g. '{"N": 3}')."""
    algo: Literal["ippo", "mappo"] = "ippo"
    """ippo: each critic sees its agent's observation; mappo: a centralised critic on
    env.state() (or the concatenated observations when the env has no state)."""
    share_parameters: bool = True
    """One policy (and critic) for all agents with a one-hot agent-id input, or one per agent."""
    schedule: str = "ppobr"
    """Clipping schedule: a number (constant), or a spec like 'ppobr', 'constant',
    'ppobr:lambda1=0.7,contraction=progress' (see ppobr.schedules.parse_schedule)."""
    per_agent: bool = True
    """One schedule per agent fed that agent's own entropy and returns, or one shared schedule
    fed the team's."""
    clip_coef: float = 0.2
    """eps0: the base clipping threshold handed to the schedule."""
    total_timesteps: int = 200_000
    """Budget in env steps (parallel env transitions, summed over env copies)."""
    num_envs: int = 8
    """Env copies stepped in lock-step by the vectoriser."""
    num_steps: int = 128
    """Env steps per copy per rollout (rollout = num_envs * num_steps env steps)."""
    learning_rate: float = 7e-4
    """Adam learning rate (actor and critic)."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over the budget."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    update_epochs: int = 4
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per epoch (split over env-time steps; all agents of a step stay together)."""
    norm_adv: bool = True
    """Normalise advantages per minibatch (over alive agent-steps)."""
    clip_vloss: bool = True
    """Clip the value update around the rollout's values (in normalised units)."""
    value_norm: bool = True
    """Train the critic on running-normalised returns (MAPPO's value normalisation)."""
    ent_coef: float = 0.01
    """Entropy bonus weight."""
    vf_coef: float = 0.5
    """Value loss weight."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    fresh_env_per_episode: bool = True
    """Build a new env instance for every episode, so that envs which keep state across
    reset() (KAZ's spawn timer) still replay exactly on resume; off saves ~0.6 ms per episode."""
    lean_aec_step: bool = True
    """Step AEC envs behind PettingZoo's aec_to_parallel wrapper without its redundant second
    observe() per agent (same transitions, ~30% cheaper steps); off: call env.step as is."""
    hidden_size: int = 64
    """Width of the two hidden layers of every actor and critic."""
    seed: int = 1
    """Seeds torch, the minibatch order and every env reset (each reset gets a drawn seed)."""
    run_dir: str | None = None
    """Where config.json, metrics.jsonl, TensorBoard events and checkpoints go (none: no files)."""
    resume: bool = False
    """Continue the run in --run-dir from its last checkpoint (same config required)."""
    checkpoint_interval: int = 10
    """Write checkpoints/latest.pt every this many iterations (and at the end)."""
    tensorboard: bool = True
    """Mirror metrics to TensorBoard event files in --run-dir."""
    progress: bool = True
    """Show a progress bar on stderr."""
    check_env: bool = False
    """Run pettingzoo.test.parallel_api_test on the env before training."""

    def __post_init__(self) -> None:
        if not _defer_validation.get():
            self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field and how to fix it."""

        def bad(name: str, fix: str) -> ValueError:
            return ValueError(f"{name}={getattr(self, name)!r} is invalid: {fix}")

        if not isinstance(self.env, str) or not self.env.strip():
            raise bad("env", "name a module with parallel_env, e.g. --env mpe2.simple_spread")
        kwargs = self.env_kwargs_dict()
        if not isinstance(kwargs, dict):
            raise bad("env_kwargs", "pass a JSON object, e.g. --env-kwargs '{\"N\": 3}'")
        if self.algo not in ("ippo", "mappo"):
            raise bad("algo", "choose ippo or mappo")
        for name in ("total_timesteps", "num_envs", "num_steps", "update_epochs",
                     "num_minibatches", "hidden_size", "checkpoint_interval"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise bad(name, "use an integer >= 1")
        if self.num_minibatches > self.num_envs * self.num_steps:
            raise bad("num_minibatches", f"use at most num_envs * num_steps = "
                                         f"{self.num_envs * self.num_steps}")
        for name, lo, hi in (("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0)):
            v = getattr(self, name)
            if not (lo <= v <= hi):
                raise bad(name, f"use a number in [{lo}, {hi}]")
        for name in ("learning_rate", "clip_coef", "max_grad_norm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise bad(name, "use a finite number > 0")
        for name in ("ent_coef", "vf_coef"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise bad(name, "use a finite number >= 0")
        if self.resume and not self.run_dir:
            raise bad("resume", "--resume needs --run-dir pointing at the run to continue")
        self.build_schedule()  # a bad --schedule spec fails here, not mid-run

    def env_kwargs_dict(self) -> dict[str, Any]:
        try:
            kwargs = json.loads(self.env_kwargs)
        except (json.JSONDecodeError, TypeError) as exc:
            raise ValueError(
                f"env_kwargs={self.env_kwargs!r} is not valid JSON ({exc}); pass an object "
                "such as --env-kwargs '{\"N\": 3}'"
            ) from None
        if not isinstance(kwargs, dict):
            raise ValueError(f"env_kwargs={self.env_kwargs!r} must be a JSON object, e.g. '{{\"N\": 3}}'")
        return kwargs

    def build_schedule(self):
        from ppobr.schedules import parse_schedule

        try:
            return parse_schedule(self.schedule, eps0=self.clip_coef)
        except ValueError as exc:
            raise ValueError(f"schedule={self.schedule!r} is invalid: {exc}") from None

    @property
    def batch_steps(self) -> int:
        """Env steps per iteration."""
        return self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        return max(1, self.total_timesteps // self.batch_steps)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "marl", **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MARLConfig:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in data.items() if k in names})


# fields that may change between a run and its resumption without changing its results
RESUME_IGNORED = ("resume", "progress", "tensorboard", "run_dir", "check_env")
