"""The configuration both trainers share: one base dataclass, one validation style.

:class:`TrainConfig` holds every field that ``ppobr train`` and ``ppobr train-marl`` have in
common, declared once with their help and checked in one place; :class:`ppobr.ppo.PPOConfig`
and :class:`ppobr.marl.MARLConfig` add what only they have. A trainer that needs another default
or a narrower help text for a shared field says so as data (``field_defaults``,
``field_help``), never by declaring the field again, and the values its preset fills a field
left at None with are quoted in that flag's help from the preset table itself
(``field_presets``). A config validates at construction
(fields a preset fills later may be None until then) and again, completely, when a trainer
resolves it. tyro turns each into a command line (:func:`cli_config`), and a bad value becomes
ppobr's one ``error:`` line rather than tyro's own error box.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, TypeVar

import tyro

from ppobr.objectives import Objective, ObjectiveSpec
from ppobr.runlog import upgrade_config
from ppobr.schedules import KL_SHORTCUTS, SCHEDULES, ScheduleSpec

__all__ = ["TrainConfig", "cli_config", "auto_run_dir", "RESUME_IGNORED", "RESUME_EXTENDABLE",
           "FLAG_ALIASES"]

RESUME_IGNORED = ("resume", "progress", "tensorboard", "torch_threads", "run_dir", "check_env",
                  "extensions", "device", "compile", "track", "wandb_project", "wandb_entity", "run_name")
"""Fields that may differ between a run and its resumption without changing its results."""
RESUME_EXTENDABLE = ("total_timesteps",)
"""Fields a resumption may raise: ``--resume`` with a larger budget extends the run."""

C = TypeVar("C", bound="TrainConfig")


@dataclass
class TrainConfig:
    """Fields and checks shared by the single-agent and the multi-agent trainer."""

    env: str = ""
    """The environment (ppobr train: a Gymnasium id; ppobr train-marl: a PettingZoo module path)."""
    env_kwargs: str = "{}"
    """Keyword arguments for the env constructor (gymnasium.make's, or the PettingZoo env's), as
    a JSON object string, e.g. '{"continuous": true}' or '{"N": 3}'."""
    schedule: str = "ppobr"
    """Clip-threshold schedule: ppobr|constant|entropy|reward|anneal, optionally with parameters
    (ppobr:lambda1=0.7,contraction=progress), or a number for a constant threshold; 'kl' is a
    shortcut for --objective kl."""
    objective: str = "clip"
    """Policy loss, a name with optional parameters: clip (PPO's clipped surrogate, the
    threshold from --schedule), kl[:target=0.01,beta=1] (KL-PPO: the adaptive KL penalty of the
    PPO paper, no clipping) or dual-clip[:c=3] (the clipped surrogate bounded below by c * A for
    negative advantages, Ye et al. 2020; with any schedule)."""
    clip_coef: float | None = 0.2
    """eps0: the base clip threshold handed to the schedule (also the value-clipping range)."""
    total_timesteps: int | None = None
    """Budget in env steps, summed over env copies (multi-agent: parallel env transitions)."""
    num_envs: int | None = None
    """Env copies stepped in lock-step."""
    num_steps: int | None = None
    """Steps per env copy per PPO iteration (rollout length: a rollout is num_envs * num_steps
    env steps)."""
    learning_rate: float | None = None
    """Adam learning rate (of the actor and the critic)."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over the budget."""
    gamma: float | None = None
    """Discount factor."""
    gae_lambda: float | None = None
    """GAE lambda."""
    update_epochs: int | None = None
    """Epochs (passes) over each rollout."""
    num_minibatches: int | None = None
    """Minibatches per epoch; must divide num_envs * num_steps (multi-agent: split over env
    steps, all agents of a step stay together)."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    clip_vloss: bool | None = True
    """Clip the value loss around the rollout's values."""
    ent_coef: float | None = None
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    target_kl: float | None = None
    """Stop an iteration's epochs early when the epoch's mean approx KL exceeds this (None: never)."""
    seed: int = 1
    """Seed of torch, numpy and the environments."""
    run_dir: str | None = None
    """Where config.json, metrics.jsonl, TensorBoard events and checkpoints go. The command
    line's default: runs/<env>__<schedule>__<seed>__<time>; from Python, None is a run without
    files."""
    resume: bool = False
    """Continue the run in --run-dir from its last checkpoint (same config; a larger
    --total-timesteps extends a finished run)."""
    checkpoint_every: int = 10
    """Write checkpoints/latest.pt every this many iterations (and at the end)."""
    tensorboard: bool = True
    """Mirror metrics to TensorBoard event files in the run directory."""
    progress: bool = True
    """Show a progress bar on stderr."""
    torch_threads: int = 1
    """torch intra-op threads (1 is fastest for small networks)."""
    device: str = "auto"
    """Where the networks, the batch and the updates live: auto, cpu, cuda, cuda:N or mps. auto
    takes an accelerator for CNN policies and populations and the CPU for one small MLP run or
    a multi-agent run; envs always step on the CPU. config.json records the resolved device."""
    compile: bool = False
    """torch.compile the update: in ppobr train the fast gradient or the autograd forward (and
    the Atari CNN's rollout step), in ppobr train-marl the networks' forward. The first
    iterations pay the compilation (15-30 s on a CPU); results equal the eager ones up to float
    rounding. Measured in docs/devices.md."""
    track: bool = False
    """Log the config and every metric to Weights & Biases, as CleanRL's --track (pip install
    'ppobr[track]'; WANDB_MODE=offline needs no account). --resume continues the same W&B run
    (docs/tracking.md)."""
    wandb_project: str = "ppobr"
    """With --track: the W&B project."""
    wandb_entity: str | None = None
    """With --track: the W&B entity (team or user; None: your default)."""
    run_name: str | None = None
    """With --track: the W&B run's name (None: the run directory's name)."""
    extensions: Annotated[list[dict[str, Any]], tyro.conf.Suppress] = field(default_factory=list)
    """(recorded) each time --resume raised total_timesteps: the budget before and after."""

    kind: ClassVar[str] = ""
    _check_on_init: ClassVar[bool] = True
    field_defaults: ClassVar[Mapping[str, Any]] = {}
    """A trainer's own defaults for fields declared here (set in a subclass's body)."""
    field_help: ClassVar[Mapping[str, str]] = {}
    """A trainer's own help for fields declared here, where the shared text says too little."""
    field_presets: ClassVar[Mapping[str, Mapping[str, Any]]] = {}
    """family -> field -> value: what the trainer's presets fill fields left at None with."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _share_fields(cls)

    def __post_init__(self) -> None:
        if self.schedule.strip().lower() in KL_SHORTCUTS:
            # the shortcut: the objective is its own setting, the schedule is then unused
            self.objective, self.schedule = "kl", "constant"
        if self._check_on_init:
            self.validate(partial=True)
            self.objective = self.objective_spec().canonical()

    # ---- validation --------------------------------------------------------------------
    def _bad(self, name: str, fix: str) -> ValueError:
        return ValueError(f"{name}={getattr(self, name)!r} is invalid: {fix}")

    def validate(self, partial: bool = False) -> None:
        """Raise ValueError naming the first bad field and how to fix it. ``partial``: skip
        fields still None (a preset fills them when the trainer resolves the config)."""

        def present(name: str) -> bool:
            if getattr(self, name) is None:
                if partial:
                    return False
                raise self._bad(name, "it has no value (set it, or let a preset fill it)")
            return True

        if not isinstance(self.env, str) or not self.env.strip():
            raise self._bad("env", "name an environment")
        self.env_kwargs_dict()
        self.objective_spec()
        for name in self._int_fields():
            if present(name):
                v = getattr(self, name)
                if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                    raise self._bad(name, "use an integer >= 1")
        for name in ("learning_rate", "clip_coef", "max_grad_norm"):
            if present(name):
                v = getattr(self, name)
                if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                    raise self._bad(name, "use a finite number > 0")
        for name in ("gamma", "gae_lambda"):
            if present(name) and not (0.0 <= getattr(self, name) <= 1.0):
                raise self._bad(name, "use a number in [0, 1]")
        for name in ("ent_coef", "vf_coef"):
            if present(name):
                v = getattr(self, name)
                if not (math.isfinite(v) and v >= 0):
                    raise self._bad(name, "use a finite number >= 0")
        if self.target_kl is not None and not (math.isfinite(self.target_kl) and self.target_kl > 0):
            raise self._bad("target_kl", "use None or a finite number > 0")
        if not isinstance(self.device, str) or not re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps",
                                                                self.device.strip().lower()):
            raise self._bad("device", "choose auto, cpu, cuda, cuda:N or mps")
        if self.resume and not self.run_dir:
            raise self._bad("resume", "--resume needs --run-dir pointing at the run to continue")
        if not (isinstance(self.wandb_project, str) and self.wandb_project.strip()):
            raise self._bad("wandb_project", "name a W&B project")
        if all(getattr(self, n) is not None for n in ("num_envs", "num_steps", "num_minibatches")):
            self._check_batch()
        if self.objective_spec().uses_epsilon:
            self.schedule_spec()  # a bad --schedule fails here, not mid-run
            if self.clip_coef is not None:
                self.build_schedule()

    def _int_fields(self) -> tuple[str, ...]:
        return ("total_timesteps", "num_envs", "num_steps", "update_epochs", "num_minibatches",
                "checkpoint_every", "torch_threads")

    def _check_batch(self) -> None:
        batch = self.num_envs * self.num_steps
        if batch % self.num_minibatches != 0:
            raise ValueError(
                f"inconsistent batch settings: num_envs * num_steps = {self.num_envs} * "
                f"{self.num_steps} = {batch} is not divisible by num_minibatches="
                f"{self.num_minibatches}; change one so the minibatches are equal")
        if batch // self.num_minibatches < 2:
            raise ValueError(
                f"inconsistent batch settings: minibatch size {batch // self.num_minibatches} "
                "is below 2 (advantage normalisation needs at least 2 samples); use fewer minibatches")

    def env_kwargs_dict(self) -> dict[str, Any]:
        try:
            kw = json.loads(self.env_kwargs)
        except (json.JSONDecodeError, TypeError) as exc:
            raise ValueError(f"env_kwargs={self.env_kwargs!r} is not valid JSON ({exc}); pass an "
                             "object such as --env-kwargs '{\"N\": 3}'") from None
        if not isinstance(kw, dict):
            raise ValueError(f"env_kwargs={self.env_kwargs!r} must be a JSON object, e.g. '{{\"N\": 3}}'")
        return kw

    # ---- the objective and the schedule --------------------------------------------------
    def objective_spec(self) -> ObjectiveSpec:
        """--objective parsed and checked against the objectives' registry."""
        try:
            return ObjectiveSpec.parse(self.objective)
        except ValueError as exc:
            raise ValueError(f"objective={self.objective!r} is invalid: {exc}") from None

    def build_objective(self) -> Objective:
        return self.objective_spec().build()

    def schedule_spec(self) -> ScheduleSpec:
        try:
            spec = ScheduleSpec.parse(self.schedule)
        except ValueError as exc:
            raise ValueError(f"schedule={self.schedule!r} is invalid: {exc}") from None
        return spec

    def schedule_build_defaults(self) -> dict[str, Any]:
        """What the trainer hands every registry schedule: ``eps0`` (the protocol's contract)."""
        return {"eps0": self.clip_coef}

    def build_schedule(self):
        if hasattr(SCHEDULES.get(self.schedule_spec().name), "elementwise_from_logp"):
            raise ValueError(f"schedule={self.schedule!r} sets one clip per language-model token from the old "
                             "policy's token probability; use it with ppobr_trl's GRPOBRTrainer or PPOBRTrainer "
                             "(token_level=True). A control run has no token probabilities to read")
        try:
            return self.schedule_spec().build(**self.schedule_build_defaults())
        except ValueError as exc:
            raise ValueError(f"schedule={self.schedule!r} is invalid: {exc}") from None

    # ---- sizes -----------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        """Env steps per iteration."""
        return self.num_envs * self.num_steps  # type: ignore[operator]

    @property
    def num_iterations(self) -> int:
        return max(1, self.total_timesteps // self.batch_size)  # type: ignore[operator]

    # ---- (de)serialisation -----------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return {"kind": self.kind, **d}

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any]) -> C:
        """Rebuild a saved config; a field this version does not know is refused by name."""
        names = {f.name for f in dataclasses.fields(cls)}
        data = {k: v for k, v in upgrade_config(data).items() if k != "kind"}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown config field(s) {unknown} in a saved {cls.__name__}; it was "
                             "written by another ppobr version (remove them, or use that version)")
        for f in dataclasses.fields(cls):
            if f.name in data and isinstance(data[f.name], list) and "tuple" in str(f.type):
                data[f.name] = tuple(data[f.name])
        return cls(**data)


def _share_fields(cls: type[TrainConfig]) -> None:
    """Give a trainer's config (a subclass, before ``@dataclass`` runs on it) its own defaults
    and help for the shared fields, as data: each field keeps its one declaration above, with
    its type and validation. A subclass that declares a shared field again is refused."""
    own = cls.__dict__
    shared = {f.name for f in dataclasses.fields(TrainConfig)}
    annotations = dict(own.get("__annotations__", {}))
    again = sorted(set(annotations) & shared)
    if again:
        raise TypeError(f"{cls.__name__} declares {again} again: TrainConfig declares each shared "
                        "field once; put a trainer's own default in field_defaults and its own help "
                        "in field_help")
    defaults, helps = own.get("field_defaults", {}), own.get("field_help", {})
    unknown = sorted((set(defaults) | set(helps)) - shared)
    if unknown:
        raise TypeError(f"{cls.__name__}: {unknown} in field_defaults/field_help are not TrainConfig fields")
    if not ({"field_defaults", "field_help", "field_presets"} & set(own)):
        return  # nothing of its own (cli_config's unchecked copy): it inherits its parent's
    parent = next(b for b in cls.__mro__[1:] if dataclasses.is_dataclass(b))
    inherited = {f.name: f for f in dataclasses.fields(parent)}
    hints = typing.get_type_hints(TrainConfig, include_extras=True)
    presets = cls.field_presets
    for name in sorted(shared):
        default = defaults.get(name, inherited[name].default)
        note = _preset_note(name, presets) if default is None else ""
        if name not in defaults and name not in helps and not note:
            continue
        if default is dataclasses.MISSING or isinstance(default, (list, dict, set)):
            raise TypeError(f"{cls.__name__}.field_defaults[{name!r}]: give an immutable default")
        conf = tyro.conf.arg(help=helps.get(name), help_behavior_hint=note or None)
        annotations[name] = Annotated[hints[name], conf]
        setattr(cls, name, default)
    cls.__annotations__ = annotations


def _preset_note(name: str, presets: Mapping[str, Mapping[str, Any]]) -> str:
    """``(default: None: the preset's, 3e-4 box2d, mujoco; 2.5e-4 classic, atari)``, from the
    preset table itself, so that a flag's help never drifts from what fills it."""
    by_value: dict[str, list[str]] = {}
    for family, row in presets.items():
        if name in row:
            v = row[name]
            shown = ("on" if v else "off") if isinstance(v, bool) else repr(v)
            by_value.setdefault(shown, []).append(family)
    if not by_value:
        return ""
    if len(by_value) == 1:
        return f"(default: None: the preset's, {next(iter(by_value))})"
    return "(default: None: the preset's, " + "; ".join(f"{v} {', '.join(f)}" for v, f in by_value.items()) + ")"


FLAG_ALIASES = {"--checkpoint-interval": "--checkpoint-every"}
"""Old flag names that still work (the multi-agent CLI's names before both CLIs shared them)."""

EXCLUSIVE_FLAGS = (("--seed", "--seeds"),)
"""A single-run flag and its population form: given together, one of them would be ignored."""


def _flag_values(argv: Sequence[str]) -> list[tuple[str, str, tuple[str, ...]]]:
    """(flag as typed, flag after :data:`FLAG_ALIASES`, its value tokens) for every ``--flag``."""
    out: list[tuple[str, str, tuple[str, ...]]] = []
    for k, a in enumerate(argv):
        if not a.startswith("--"):
            continue
        flag, eq, val = a.partition("=")
        if eq:
            values: tuple[str, ...] = (val,)
        else:
            j = k + 1
            while j < len(argv) and not argv[j].startswith("--"):
                j += 1
            values = tuple(argv[k + 1:j])
        out.append((flag, FLAG_ALIASES.get(flag, flag), values))
    return out


def check_flags(argv: Sequence[str]) -> list[str]:
    """Refuse flags that contradict each other, in one line: a single-run flag with its
    population form, or one setting given twice (two spellings included) with different
    values. Returns ``argv`` with old flag names spelled the current way."""
    given: dict[str, tuple[str, tuple[str, ...]]] = {}
    for typed, flag, values in _flag_values(argv):
        if flag in given and given[flag][1] != values:
            first = given[flag][0]
            raise ValueError(f"{first} {' '.join(given[flag][1])} and {typed} {' '.join(values)} contradict "
                             f"each other: {flag} takes one value, give it once")
        given.setdefault(flag, (typed, values))
    for a, b in EXCLUSIVE_FLAGS:
        if a in given and b in given:
            raise ValueError(f"{a} and {b} contradict each other: {a} trains one run, {b} a population "
                             f"of one run per seed; give one of them")
    out = []
    for a in argv:
        flag, eq, val = a.partition("=")
        out.append(FLAG_ALIASES.get(flag, flag) + eq + val if a.startswith("--") else a)
    return out


def auto_run_dir(env: str, schedule: str, objective: str, seeds: str) -> str:
    """The command lines' run directory when --run-dir is not given: CleanRL-style
    ``runs/<env>__<schedule>__<seeds>__<time>``, so the same command twice never collides."""
    sched = "kl" if objective.split(":")[0] == "kl" else schedule.split(":")[0].replace("/", "_")
    return f"runs/{env.replace('/', '_')}__{sched}__{seeds}__{time.strftime('%Y%m%d-%H%M%S')}"


def cli_config(cls: type[C], argv: Sequence[str], prog: str, description: str | None = None) -> C:
    """Parse ``argv`` into ``cls`` with tyro, then validate outside tyro so that a bad value is
    a ``ValueError`` (ppobr's one-line ``error:``, exit 2), not tyro's error box. Flags that
    contradict each other are refused first (:func:`check_flags`)."""
    import tyro

    argv = check_flags(argv)
    unchecked = type(cls.__name__, (cls,), {"_check_on_init": False, "__doc__": cls.__doc__,
                                            "__module__": cls.__module__})
    parsed = tyro.cli(unchecked, args=list(argv), prog=prog, description=description)
    config = cls(**{f.name: getattr(parsed, f.name) for f in dataclasses.fields(cls)})
    if config.track:
        from ppobr.tracking import import_wandb

        import_wandb()  # a missing wandb is one line, before anything starts
    return config
