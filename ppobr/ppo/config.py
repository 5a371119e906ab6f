"""Configuration of the single-agent trainer: the shared fields plus what only it has.

Fields left at ``None`` are filled from the preset of the env's family (``ppobr.presets``,
CleanRL's defaults): ``classic`` (classic control), ``box2d`` (discrete Box2D, e.g. LunarLander),
``mujoco`` (continuous control, also used for continuous Box2D), ``atari``. Everything is
overridable.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

import tyro

from ppobr.config import TrainConfig
from ppobr.presets import FAMILIES, PRESETS, env_rules

__all__ = ["PPOConfig", "PRESETS", "FAMILIES", "VECTOR_ENVS"]

VECTOR_ENVS = ("sync", "async", "envpool", "auto")
"""The ``--vector-env`` backends (``ppobr.ppo.vector.make_vector_env`` builds them)."""


POLICIES = ("auto", "mlp", "cnn", "lstm")
"""The built-in networks --policy names (anything else is a module:function factory)."""


@dataclass
class PPOConfig(TrainConfig):
    """PPO / PPO-BR on a Gymnasium environment."""

    # the shared fields (TrainConfig declares them once): this trainer's defaults, help and presets
    field_defaults: ClassVar[dict[str, Any]] = {"env": "CartPole-v1", "clip_coef": None, "clip_vloss": None}
    field_help: ClassVar[dict[str, str]] = {"env": (
        "Gymnasium env id, or module:EnvId to import the module that registers it first "
        "(minigrid:MiniGrid-Empty-5x5-v0); ALE ids like ALE/Pong-v5 need the atari extra. config.json "
        "records a third-party env with its package (popgym:popgym-PositionOnlyCartPoleEasy-v0).")}
    field_presets: ClassVar[dict[str, dict[str, Any]]] = PRESETS

    env_fn: str | None = None
    """module:function returning a gymnasium.Env, used instead of --env (from Python, pass the
    function itself: PPOTrainer(config, env_fn=make_env)); config.json records its path, and
    env then holds the built env's id or class name."""
    vector_env: Literal["sync", "async", "envpool", "auto"] = "auto"
    """How the env copies are stepped: sync (in this process), async (subprocess workers, one
    per core; same results as sync, seed for seed), envpool (the envpool library's C++ thread
    pool, pip install envpool; its own env implementations), or auto: async for the members of a
    population on a machine with more than one core (their envs then step at once, on every
    core), sync otherwise. A resume may switch it: sync and async resume exactly, envpool starts
    fresh episodes (docs/vector-env.md). config.json records the resolved backend."""
    preset: Literal[("auto", *FAMILIES)] = "auto"  # type: ignore[valid-type]  # the rows of ppobr.presets
    """Which preset row to use; auto picks the env family's (ppobr.families)."""
    normalize_obs: bool | None = None
    """Running mean/std observation normalisation (preset: on for mujoco)."""
    normalize_reward: bool | None = None
    """Scale rewards by the std of the discounted return (preset: on for mujoco)."""
    obs_clip: float = 10.0
    """Clip normalised observations to [-obs_clip, obs_clip]."""
    reward_clip: float = 10.0
    """Clip scaled rewards to [-reward_clip, reward_clip]."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layers of the MLP actor and critic (separate networks); --net-arch sets them apart."""
    net_arch: str | None = None
    """Hidden layers of the actor (pi) and critic (vf) MLPs: '64,64' for both, or
    'pi=64,64;vf=256,256'. None: hidden_sizes for both."""
    activation: Literal["tanh", "relu"] = "tanh"
    """The MLPs' activation. tanh on a flat Box observation keeps the fast update; relu (and
    every other network) trains through autograd."""
    obs_keys: str | None = None
    """Dict or Tuple observations: the entries the policy sees, comma-separated
    ('image,direction'); None: all (a Text entry such as MiniGrid's mission must be left out)."""
    policy: str = "auto"
    """The network: auto (built from the spaces: MLP, CNN for images, one-hot for discrete
    observations), mlp or cnn (the same, asserting which), lstm (the space's encoder, then an
    LSTM: memory for partially observed tasks; --lstm-hidden) or module:function naming a
    factory (observation_space, action_space) -> torch.nn.Module that follows the protocol of
    docs/spaces.md. From Python, pass the factory
    itself: PPOTrainer(config, policy=make_net)."""
    lstm_hidden: int = 128
    """--policy lstm: the LSTM's width (the state of each env copy is h and c of this size)."""
    update_path: Annotated[str | None, tyro.conf.Suppress] = None
    """(resolved) how the update computes its gradient: fast (the hand-written gradient of the
    built-in tanh MLP), stacked (the same network through autograd) or autograd (any other
    network, through its modules); recorded in config.json."""
    sticky_actions: bool = False
    """Atari only: ALE v5's sticky actions (repeat_action_probability 0.25); off matches the
    CleanRL setting behind its Pong figure."""
    fast_update: bool = True
    """MLP policies: the update's gradient written out by hand (ppobr.fast), about a third
    cheaper than autograd; off: autograd through the reference math (the same results up to
    float rounding)."""
    seeds: tuple[int, ...] = ()
    """Train one run per seed as a population (stacked parameters and batched updates):
    RUN_DIR/seed-<N>/ is each seed's own run. Empty: one run with --seed."""
    population_processes: int = 0
    """With --seeds: how many processes share the population's members (each process trains
    its members as one stacked population, their envs stepped in-process). 0 (auto): one per
    core, at most one per member; 1: every member in this process (its envs then step in
    worker processes where cores allow). A member's results do not depend on it."""
    schedule_defaults: Annotated[dict[str, Any] | None, tyro.conf.Suppress] = None
    """(resolved from the env's preset rules) schedule parameters applied unless --schedule sets
    them, e.g. lambda1=0.7 for LunarLander; recorded in config.json."""

    kind: ClassVar[str] = "ppo"

    # ---- resolution -------------------------------------------------------------------
    def resolved(self, family: str) -> PPOConfig:
        """A copy with every None filled from ``family``'s preset and the env's rules, validated."""
        if family not in PRESETS:
            raise ValueError(f"preset={family!r} is unknown; choose one of {FAMILIES}")
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for key, val in PRESETS[family].items():
            if values[key] is None:
                values[key] = val
        values["preset"] = family
        if values["schedule_defaults"] is None:
            rules: dict[str, Any] = {}
            for rule in env_rules(values["env"]):
                rules.update(rule.schedule_defaults)
            values["schedule_defaults"] = rules
        out = PPOConfig(**values)
        out.validate()
        return out

    def validate(self, partial: bool = False) -> None:
        super().validate(partial)
        if None not in (self.total_timesteps, self.num_envs, self.num_steps) and \
                self.total_timesteps < self.num_envs * self.num_steps:
            # the multi-agent trainer runs one rollout instead; here the budget is a contract
            raise ValueError(
                f"total_timesteps={self.total_timesteps} is smaller than one rollout "
                f"(num_envs * num_steps = {self.num_envs * self.num_steps}); raise it or shorten the rollout")
        if not (isinstance(self.population_processes, int) and self.population_processes >= 0):
            raise self._bad("population_processes", "use 0 (one per core) or a number of processes >= 1")
        if self.vector_env not in VECTOR_ENVS:
            raise self._bad("vector_env", f"choose one of {', '.join(VECTOR_ENVS)}")
        for name in ("obs_clip", "reward_clip"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and v == v and v != float("inf")):
                raise self._bad(name, "use a finite number > 0")
        if not (len(self.hidden_sizes) >= 1 and all(isinstance(h, int) and h >= 1 for h in self.hidden_sizes)):
            raise self._bad("hidden_sizes", "give one or more positive layer widths")
        self.arch()
        if self.activation not in ("tanh", "relu"):
            raise self._bad("activation", "choose tanh or relu")
        if self.obs_keys is not None and not all(k.strip() for k in str(self.obs_keys).split(",")):
            raise self._bad("obs_keys", "give comma-separated key names such as 'image,direction'")
        if self.policy not in POLICIES and ":" not in self.policy:
            raise self._bad("policy", f"give {', '.join(POLICIES)}, or module:function naming a factory "
                                      "(observation_space, action_space) -> torch.nn.Module")
        if not (isinstance(self.lstm_hidden, int) and not isinstance(self.lstm_hidden, bool) and self.lstm_hidden >= 1):
            raise self._bad("lstm_hidden", "use an integer >= 1")
        if self.policy == "lstm":
            # what a recurrent policy cannot honour, each named
            if len(self.seeds) > 1:
                raise self._bad("policy", "--policy lstm trains one run per process; --seeds (a population of "
                                          "stacked MLPs) cannot take it: run one seed per command")
            if self.compile:
                raise self._bad("policy", "--policy lstm cannot honour --compile (the LSTM unrolls step by "
                                          "step over a rollout); drop --compile")
            if self.num_envs is not None and self.num_minibatches is not None \
                    and self.num_envs % self.num_minibatches:
                raise self._bad("policy", f"with --policy lstm a minibatch is whole env sequences, so "
                                          f"num_minibatches={self.num_minibatches} must divide "
                                          f"num_envs={self.num_envs}")

    def arch(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(actor, critic) hidden layers, from net_arch ('64,64' or 'pi=64,64;vf=256,256') or
        hidden_sizes."""
        if self.net_arch is None:
            return tuple(self.hidden_sizes), tuple(self.hidden_sizes)
        if tuple(self.hidden_sizes) != (64, 64):
            raise self._bad("net_arch", "give net_arch or hidden_sizes, not both")
        fix = "give widths such as '64,64', or 'pi=64,64;vf=256,256'"

        def widths(text: str) -> tuple[int, ...]:
            try:
                out = tuple(int(w) for w in text.split(","))
            except ValueError:
                raise self._bad("net_arch", fix) from None
            if not out or min(out) < 1:
                raise self._bad("net_arch", fix)
            return out

        text = self.net_arch.replace(" ", "")
        if "=" not in text:
            both = widths(text)
            return both, both
        parts = dict(p.partition("=")[::2] for p in text.split(";") if p)
        if set(parts) != {"pi", "vf"}:
            raise self._bad("net_arch", fix)
        return widths(parts["pi"]), widths(parts["vf"])

    def schedule_defaults_for(self, name: str) -> dict[str, Any]:
        from ppobr.schedules import SCHEDULES

        defaults: dict[str, Any] = {"eps0": self.clip_coef}
        cls = SCHEDULES.get(name)
        for key, val in (self.schedule_defaults or {}).items():
            # a preset's suggestion (LunarLander's lambda1) reaches only schedules that take it
            if cls is not None and key in _init_params(cls):
                defaults[key] = val
        return defaults

    def schedule_build_defaults(self) -> dict[str, Any]:
        return self.schedule_defaults_for(self.schedule_spec().name)

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches  # type: ignore[operator]

    @property
    def num_iterations(self) -> int:
        return self.total_timesteps // self.batch_size  # type: ignore[operator]

    @property
    def uses_kl_penalty(self) -> bool:
        return self.objective_spec().name == "kl"


def _init_params(cls: type) -> set[str]:
    """The parameters ``cls(...)`` names explicitly (not those it forwards through **kwargs:
    RewardOnlySchedule fixes lambda1 and must not receive it)."""
    import inspect

    params = inspect.signature(cls.__init__).parameters.values()
    return {p.name for p in params if p.name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
