"""The multi-agent trainer's configuration: the shared fields plus what only it has.

tyro turns it into the ``ppobr train-marl`` command line (:func:`ppobr.config.cli_config`); a
bad value fails at construction with a message that names the field and the fix. Fields left at
``None`` are filled from the env family's preset (``ppobr.presets.MARL_PRESETS``: mpe, sisl,
butterfly, default).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from ppobr.config import RESUME_IGNORED, TrainConfig
from ppobr.marl.families import find_marl_family
from ppobr.presets import MARL_FAMILIES, MARL_PRESETS

__all__ = ["MARLConfig", "RESUME_IGNORED", "VECTOR_ENVS"]

VECTOR_ENVS = ("sync", "async", "auto")
"""The ``--vector-env`` backends of ``ppobr train-marl``."""


@dataclass
class MARLConfig(TrainConfig):
    """Multi-agent PPO (IPPO / MAPPO) with PPO-BR clipping thresholds over a PettingZoo Parallel env."""

    # the shared fields (TrainConfig declares them once): this trainer's defaults, help and presets
    field_defaults: ClassVar[dict[str, Any]] = {"env": "mpe2.simple_spread", "total_timesteps": 200_000}
    field_help: ClassVar[dict[str, str]] = {"env": (
        "Import path of a module with parallel_env (e.g. mpe2.simple_spread or mpe2:simple_spread, "
        "pettingzoo.sisl.multiwalker; without _vN the newest installed version), or module:function "
        "returning a ParallelEnv. A factory handed to MARLTrainer(config, env_fn=...) is recorded "
        "here by its module:function path.")}
    field_presets: ClassVar[dict[str, dict[str, Any]]] = MARL_PRESETS

    preset: Literal[("auto", *MARL_FAMILIES)] = "auto"  # type: ignore[valid-type]  # the rows of MARL_PRESETS
    """Which family defaults fill the fields left unset; auto picks from the env's package."""
    algo: Literal["ippo", "mappo"] = "ippo"
    """ippo: each critic sees its agent's observation; mappo: a centralised critic on
    env.state() (or the concatenated observations when the env has no state)."""
    share_parameters: bool = True
    """One policy (and critic) for all agents with a one-hot agent-id input, or one per agent."""
    per_agent: bool = True
    """One schedule per agent fed that agent's own entropy and returns, or one shared schedule
    fed the team's."""
    dead_agents: Literal["mask", "zero-state"] = "mask"
    """mask: a dead agent's steps leave every loss (PettingZoo's semantics: it has no
    observation). zero-state: MAPPO's rule, it stays in the batch with a zero observation and
    its id; its actions count in no policy loss, its value target follows the team's reward
    (the mean over the agents that acted) until the team's episode ends."""
    value_norm: bool = True
    """Train the critic on running-normalised returns (MAPPO's value normalisation)."""
    fresh_env_per_episode: bool | None = None
    """Build a new env instance for every episode, so that envs which keep state across
    reset() (KAZ's spawn timer) still replay exactly on resume (preset: off for mpe, whose
    reset rebuilds everything from the seed; on elsewhere). Off saves ~1 ms per MPE episode."""
    lean_aec_step: bool = True
    """Step AEC envs behind PettingZoo's aec_to_parallel wrapper without its redundant second
    observe() per agent (same transitions, ~30% cheaper steps); off: call env.step as is."""
    vector_env: Literal["sync", "async", "auto"] = "sync"
    """How the env copies are stepped: sync (in this process), async (in blocks, one per core:
    this process steps one, a worker process each other; the same results as sync, seed for
    seed; it pays only where a core is free, see docs/marl.md), or auto: async on a machine
    with more than one core when num_envs >= 2, sync otherwise. A resume may switch it (both
    restore the same checkpoints); config.json records the resolved backend."""
    hidden_size: int = 64
    """Width of the two hidden layers of every actor and critic."""
    policy: Literal["auto", "mlp", "cnn", "lstm"] = "auto"
    """The networks: auto (from the spaces: the fast MLP on flat Box observations, else one
    network per space group with the single-agent encoders: a CNN for images, one-hot for
    discrete entries), mlp or cnn (the same, asserting which), lstm (MAPPO's recurrent variant:
    an LSTM actor and an LSTM critic per agent; --lstm-hidden). See docs/marl.md."""
    lstm_hidden: int = 64
    """--policy lstm: the width of each agent's actor and critic LSTM."""
    obs_keys: str | None = None
    """Dict observations: the entries each agent's policy sees, comma-separated ('image,direction');
    None: all (obs['action_mask'] is the action mask, never an input)."""
    check_env: bool = False
    """Run pettingzoo.test.parallel_api_test on the env before training."""

    kind: ClassVar[str] = "marl"

    def resolved(self) -> MARLConfig:
        """A copy with every None filled from the env family's preset, validated completely."""
        family = find_marl_family(self.env).preset if self.preset == "auto" else self.preset  # ppobr.marl.families
        if family not in MARL_PRESETS:
            raise self._bad("preset", f"choose auto or one of {MARL_FAMILIES}")
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for key, val in MARL_PRESETS[family].items():
            if values[key] is None:
                values[key] = val
        values["preset"] = family
        out = MARLConfig(**values)
        out.validate()
        return out

    def validate(self, partial: bool = False) -> None:
        super().validate(partial)
        if self.dead_agents not in ("mask", "zero-state"):
            raise self._bad("dead_agents", "choose mask or zero-state")
        if self.fresh_env_per_episode is not None and not isinstance(self.fresh_env_per_episode, bool):
            raise self._bad("fresh_env_per_episode", "use true or false (or leave it to the preset)")
        if self.vector_env not in VECTOR_ENVS:
            raise self._bad("vector_env", f"choose one of {', '.join(VECTOR_ENVS)}")
        if not isinstance(self.hidden_size, int) or isinstance(self.hidden_size, bool) or self.hidden_size < 1:
            raise self._bad("hidden_size", "use an integer >= 1")
        if not isinstance(self.lstm_hidden, int) or isinstance(self.lstm_hidden, bool) or self.lstm_hidden < 1:
            raise self._bad("lstm_hidden", "use an integer >= 1")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MARLConfig:
        data = dict(data)
        data.pop("agents", None)  # recorded next to the config, not a setting
        data.pop("policy_fn", None)  # the path of a policy= factory, also recorded next to it
        return super().from_dict(data)
