"""The benchmark suites, declared as data: tasks, methods, scales.

A *task* is an environment (or a language-model task) with a step budget per scale; a *method*
is one clip-threshold rule (or trainer variant); a *run* is (task, method, seed). Every run is
an ordinary ppobr run directory produced by a command line, so any run can be reproduced by
hand with the command the runner prints.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Task", "Method", "Suite", "SUITES", "SCALES", "METHODS", "FAMILIES", "ROLES", "get_suite",
           "RunSpec", "reference", "comparisons"]

SCALES = ("smoke", "small", "paper")


FAMILIES = ("gym", "marl", "lm")
"""Trainer families: gym (``ppobr train``), marl (``ppobr train-marl``), lm (the TRL task)."""
ROLES = ("baseline", "treatment", "ablation", "control", "alternative", "variant", "peer")
"""What a method is in the comparison:

* ``baseline`` — what others are measured against. The family's *reference* is its one baseline
  that names no ``versus`` (PPO, IPPO, TRL PPO): the convergence threshold comes from it. Other
  baselines (MAPPO, GRPO) are the baseline of their own PPO-BR variants and are themselves
  compared with the reference.
* ``treatment`` — PPO-BR in one of its forms;
* ``ablation`` — PPO-BR with one of its two terms removed (the paper's entropy-only and
  reward-guided baselines);
* ``control`` — a method that tests another explanation of a treatment's effect (a constant clip
  as wide as PPO-BR's starting threshold);
* ``alternative`` — another published way to adapt the trust region (the paper's KL-PPO and
  Annealed PPO baselines);
* ``variant`` — the baseline with another network or input handling (a recurrent policy, the
  action mask ignored): what that choice is worth on the task;
* ``peer`` — another library's implementation (Stable-Baselines3, sb3-contrib) at its own
  defaults, same env, steps and seeds (``benchmarks.peers``): does ppobr learn as well, and how
  fast is it, whole process against whole process?
"""


@dataclass(frozen=True)
class Method:
    name: str
    """Short name used in tables (e.g. ``ppobr-plateau``)."""
    family: str
    """Which trainer family the method belongs to: gym, marl or lm."""
    args: tuple[str, ...]
    """Extra command-line arguments that select the method."""
    description: str = ""
    role: str = "treatment"
    """One of ``ROLES``."""
    versus: tuple[str, ...] = ()
    """The methods of the same family this one is compared against, its own baseline first; the
    report writes a row of the paper's claims for each. Empty only for the family's reference."""
    runner: str = "ppobr"
    """What runs it: ``ppobr`` (the family's trainer) or ``sb3`` (``python -m benchmarks.peers``)."""

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"method {self.name!r}: family={self.family!r}; choose one of {FAMILIES}")
        if self.role not in ROLES:
            raise ValueError(f"method {self.name!r}: role={self.role!r}; choose one of {ROLES}")
        if self.role != "baseline" and not self.versus:
            raise ValueError(f"method {self.name!r}: a {self.role} names the method(s) it is compared "
                             "against, its baseline first (versus=(\"ppo\",) for example)")
        if self.name in self.versus:
            raise ValueError(f"method {self.name!r}: versus names the method itself")


@dataclass(frozen=True)
class Task:
    name: str
    kind: str
    """gym (ppobr train), marl (ppobr train-marl) or lm (the TRL task)."""
    env: str
    budgets: dict[str, int]
    """Env steps per scale (for lm: PPO iterations / GRPO steps)."""
    seeds: dict[str, int]
    """Seeds per scale."""
    args: tuple[str, ...] = ()
    """Extra arguments for every run of the task."""
    smoke_args: tuple[str, ...] = ()
    """Extra arguments at the smoke scale only (tiny rollouts so a run takes seconds)."""
    paper_args: tuple[str, ...] = ()
    """Extra arguments at the paper scale only."""


# ---- methods -------------------------------------------------------------------------
# one entry per method, all of its meaning in the entry: declaration order is table order
SWEEP_TAUS = (0.05, 0.2, 0.5, 1.0)
SWEEP_WINDOWS = (5, 10, 20)
GYM_METHODS = {
    m.name: m for m in [
        Method("ppo", "gym", ("--schedule", "constant"), "PPO, constant epsilon = eps0",
               role="baseline"),
        # PPO-BR starts at full entropy, eps0 (1 + lambda1 tanh 1) = 0.276 with the defaults,
        # and on short budgets stays near it: this control asks whether PPO-BR is more than a
        # wider constant clip
        Method("ppo-wide", "gym", ("--schedule", "constant:epsilon=0.276"),
               "control: PPO, constant epsilon = 0.276, PPO-BR's threshold at the start",
               role="control", versus=("ppo",)),
        Method("ppobr-plateau", "gym", ("--schedule", "ppobr"),
               "PPO-BR, contracts as reward progress stalls (the paper's prose; our default)",
               role="treatment", versus=("ppo", "ppo-wide")),
        Method("ppobr-progress", "gym", ("--schedule", "ppobr:contraction=progress"),
               "PPO-BR, Eq. 6 literally (contracts while reward rises)",
               role="treatment", versus=("ppo", "ppo-wide")),
        # entropy-only widens like PPO-BR does at the start, so the wide clip controls it too;
        # reward-only starts at eps0 and only contracts, so a wider clip is no control for it
        Method("entropy-only", "gym", ("--schedule", "entropy"), "ablation: lambda2 = 0",
               role="ablation", versus=("ppo", "ppo-wide")),
        Method("reward-only", "gym", ("--schedule", "reward"), "ablation: lambda1 = 0",
               role="ablation", versus=("ppo",)),
        Method("anneal", "gym", ("--schedule", "anneal"), "Annealed PPO: eps0 -> 0 linearly",
               role="alternative", versus=("ppo",)),
        Method("kl-ppo", "gym", ("--schedule", "kl"), "adaptive KL penalty, no clipping",
               role="alternative", versus=("ppo",)),
        # beyond PPO-BR: does any adaptive trust-region rule beat a well-chosen constant clip?
        # the constants make "the best constant" a measured grid: 0.1, 0.2 (ppo), 0.276 (ppo-wide), 0.3
        Method("ppo-0.1", "gym", ("--schedule", "constant:epsilon=0.1"), "control: PPO, constant epsilon = 0.1",
               role="control", versus=("ppo",)),
        Method("ppo-0.3", "gym", ("--schedule", "constant:epsilon=0.3"), "control: PPO, constant epsilon = 0.3",
               role="control", versus=("ppo",)),
        Method("kl-target", "gym", ("--schedule", "kl-target"),
               "epsilon x/÷ 1.5 to hold the approx KL near 0.01 (rl_games' lr rule, on the clip)",
               role="alternative", versus=("ppo", "ppo-0.1", "ppo-wide", "ppo-0.3")),
        Method("clip-higher", "gym", ("--schedule", "clip-higher"), "DAPO's clip-higher, 0.2 / 0.28",
               role="alternative", versus=("ppo", "ppo-0.1", "ppo-wide", "ppo-0.3")),
        Method("dual-clip", "gym", ("--objective", "dual-clip", "--schedule", "constant"),
               "dual-clip PPO (Ye et al. 2020), c = 3, constant epsilon = eps0",
               role="alternative", versus=("ppo", "ppo-0.1", "ppo-wide", "ppo-0.3")),
        # the open-point sweep: PPO-BR's reward-term temperature tau and smoothing window k,
        # every pair spelled out (the default has moved once; the sweep's names never do)
        *[Method(f"ppobr-tau{tau:g}-w{w}", "gym", ("--schedule", f"ppobr:temperature={tau:g},window={w}"),
                 f"sweep: PPO-BR with tau = {tau:g}, window = {w}", role="ablation", versus=("ppo",))
          for tau in SWEEP_TAUS for w in SWEEP_WINDOWS],
    ]
}
MARL_METHODS = {
    m.name: m for m in [
        Method("ippo", "marl", ("--algo", "ippo", "--schedule", "constant"),
               "IPPO, constant epsilon", role="baseline"),
        Method("ippo-ppobr-shared", "marl", ("--algo", "ippo", "--schedule", "ppobr", "--no-per-agent"),
               "IPPO, one PPO-BR threshold for the team", role="treatment", versus=("ippo",)),
        Method("ippo-ppobr-per-agent", "marl", ("--algo", "ippo", "--schedule", "ppobr", "--per-agent"),
               "IPPO, one PPO-BR threshold per agent", role="treatment", versus=("ippo",)),
        Method("mappo", "marl", ("--algo", "mappo", "--schedule", "constant"),
               "MAPPO (centralised critic), constant epsilon", role="baseline", versus=("ippo",)),
        Method("mappo-ppobr-shared", "marl", ("--algo", "mappo", "--schedule", "ppobr", "--no-per-agent"),
               "MAPPO, one PPO-BR threshold for the team", role="treatment", versus=("mappo",)),
        Method("mappo-ppobr-per-agent", "marl", ("--algo", "mappo", "--schedule", "ppobr", "--per-agent"),
               "MAPPO, one PPO-BR threshold per agent", role="treatment", versus=("mappo",)),
        # beyond PPO-BR. clip-higher's thresholds are constants, so per agent it is the shared rule
        # exactly; kl-target per agent steers each agent's clip by its own samples' KL
        *[Method(f"{algo}-{rule}-{how}", "marl", ("--algo", algo, "--schedule", rule, f"--{flag}"),
                 f"{algo.upper()}, {rule}, {'one threshold per agent' if how == 'per-agent' else 'one for the team'}",
                 role="alternative", versus=(algo,))
          for algo in ("ippo", "mappo") for rule in ("kl-target", "clip-higher")
          for how, flag in (("shared", "no-per-agent"), ("per-agent", "per-agent"))
          if not (rule == "clip-higher" and how == "per-agent")],
    ]
}
LM_METHODS = {
    m.name: m for m in [
        Method("trl-ppo", "lm", ("--method", "trl-ppo"), "TRL PPO, constant clip (PPOBRTrainer without a schedule)",
               role="baseline"),
        Method("ppobr-ppo", "lm", ("--method", "ppobr-ppo"), "PPO with a scalar PPO-BR threshold",
               role="treatment", versus=("trl-ppo",)),
        Method("ppobr-ppo-token", "lm", ("--method", "ppobr-ppo-token"),
               "PPO with a per-token PPO-BR threshold", role="treatment", versus=("trl-ppo",)),
        Method("grpo", "lm", ("--method", "grpo"), "GRPO, constant clip (GRPOBRTrainer without a schedule)",
               role="baseline", versus=("trl-ppo",)),
        Method("dapo", "lm", ("--method", "dapo"), "GRPO with DAPO's clip-higher (0.2 / 0.28)",
               role="alternative", versus=("grpo",)),
        Method("gspo", "lm", ("--method", "gspo"), "GSPO: sequence-level ratio, clip 3e-4 / 4e-4",
               role="alternative", versus=("grpo",)),
        # PPO-BR on GRPO against its constant baseline and against today's clipping variants
        Method("grpo-ppobr", "lm", ("--method", "grpo-ppobr"), "GRPO with a scalar PPO-BR threshold",
               role="treatment", versus=("grpo", "dapo", "gspo", "grpo-wide")),
        Method("grpo-ppobr-token", "lm", ("--method", "grpo-ppobr-token"),
               "GRPO with a per-token PPO-BR threshold", role="treatment",
               versus=("grpo", "dapo", "gspo", "grpo-wide")),
        # a constant clip at PPO-BR's starting threshold (0.276): is PPO-BR more than a wider clip?
        Method("grpo-wide", "lm", ("--method", "grpo-wide"), "GRPO with a constant clip of 0.276",
               role="alternative", versus=("grpo",)),
        # the per-token rule from the old token probability (TokenProbabilitySchedule)
        Method("grpo-token-prob", "lm", ("--method", "grpo-token-prob"),
               "GRPO with per-token bounds from the old token probability", role="alternative",
               versus=("grpo", "dapo")),
        Method("ppo-token-prob", "lm", ("--method", "ppo-token-prob"),
               "PPO with per-token bounds from the old token probability", role="alternative", versus=("trl-ppo",)),
        Method("grpo-ppobr-token-logv", "lm", ("--method", "grpo-ppobr-token", "--entropy-normaliser", "log_vocab"),
               "GRPO + per-token PPO-BR, entropy normalised by log V instead of the initial entropy",
               role="ablation", versus=("grpo", "grpo-ppobr-token")),
    ]
}
# the generic-spaces suites (Dict / image / discrete observations, memory, masks): ppobr's own
# variants and the peers a user of SB3 would reach for, kept apart from GYM_METHODS so that the
# suites built from it keep their meaning
GENERIC_METHODS = {
    m.name: m for m in [
        Method("ppo-lstm", "gym", ("--schedule", "constant", "--policy", "lstm"),
               "PPO with an LSTM policy (--policy lstm), constant epsilon = eps0", role="variant", versus=("ppo",)),
        Method("ppobr-lstm", "gym", ("--schedule", "ppobr", "--policy", "lstm"),
               "PPO-BR with an LSTM policy", role="treatment", versus=("ppo-lstm",)),
        Method("ppo-unmasked", "gym", ("--schedule", "constant", "--env-kwargs", '{"mask": false}'),
               "PPO on the same env with its action mask hidden (MaskedChoice's mask=False)", role="variant",
               versus=("ppo",)),
        # the implementation apart from the defaults: ppobr's PPO at SB3's PPO hyperparameters (one
        # env, 2048 steps, minibatches of 64, 10 epochs, lr 3e-4 held, no entropy bonus, no value clip)
        Method("ppo-sb3hp", "gym", ("--schedule", "constant", "--num-envs", "1", "--num-steps", "2048",
                                    "--num-minibatches", "32", "--update-epochs", "10", "--learning-rate", "3e-4",
                                    "--no-anneal-lr", "--ent-coef", "0.0", "--clip-vloss", "False"),
               "PPO at SB3's default hyperparameters instead of CleanRL's", role="variant", versus=("ppo",)),
        Method("sb3-ppo", "gym", ("--algo", "ppo"),
               "Stable-Baselines3 PPO at its defaults, MultiInputPolicy / CnnPolicy / MlpPolicy by space",
               role="peer", versus=("ppo",), runner="sb3"),
        Method("sb3-recurrent-ppo", "gym", ("--algo", "recurrent-ppo"),
               "sb3-contrib RecurrentPPO at its defaults (MlpLstmPolicy)", role="peer",
               versus=("ppo-lstm", "ppo"), runner="sb3"),
        Method("sb3-maskable-ppo", "gym", ("--algo", "maskable-ppo"),
               "sb3-contrib MaskablePPO at its defaults (masks from action_masks())", role="peer",
               versus=("ppo",), runner="sb3"),
    ]
}
METHODS: dict[str, Method] = {**GYM_METHODS, **GENERIC_METHODS, **MARL_METHODS, **LM_METHODS}


def _check_comparisons(methods: dict[str, Method]) -> None:
    """Every ``versus`` names a method of the same family, and every family has one reference."""
    for m in methods.values():
        for b in m.versus:
            if b not in methods or methods[b].family != m.family:
                raise ValueError(f"method {m.name!r}: versus names {b!r}, which is not a {m.family} method")
    for family in {m.family for m in methods.values()}:
        refs = [m.name for m in methods.values() if m.family == family and m.role == "baseline" and not m.versus]
        if len(refs) != 1:
            raise ValueError(f"{family} methods need exactly one baseline with no versus (the reference); "
                             f"found {refs}")


_check_comparisons(METHODS)


def reference(family: str) -> str | None:
    """The family's reference method: its baseline that is compared with nothing."""
    refs = [m.name for m in METHODS.values() if m.family == family and m.role == "baseline" and not m.versus]
    return refs[0] if refs else None


def comparisons(methods: list[str]) -> list[tuple[str, str]]:
    """(method, what it is compared against) for every pair whose both sides are in ``methods``,
    in ``methods``' order, each method's own baseline first."""
    present = set(methods)
    return [(m, b) for m in methods if m in METHODS for b in METHODS[m].versus if b in present]

# tiny rollouts so that a smoke run is seconds, whatever the family's preset
_SMOKE_GYM = ("--num-envs", "1", "--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "2")
_SMOKE_MARL = ("--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "1")
_SMOKE_ATARI = ("--num-envs", "2", "--num-steps", "32", "--num-minibatches", "2", "--update-epochs", "1")


def _gym(name: str, env: str, small: int, paper: int, smoke: int = 1024, args: tuple[str, ...] = (),
         smoke_args: tuple[str, ...] = _SMOKE_GYM) -> Task:
    return Task(name, "gym", env, {"smoke": smoke, "small": small, "paper": paper},
                {"smoke": 1, "small": 3, "paper": 5}, args, smoke_args)


_MARL_PAPER_ARGS = ("--update-epochs", "10")
TASKS: dict[str, Task] = {t.name: t for t in [
    # small: sized so the control suite (3 tasks x 7 methods x 3 seeds) is ~1 hour on 2 cores
    _gym("CartPole-v1", "CartPole-v1", small=100_000, paper=500_000),
    _gym("LunarLander-v3", "LunarLander-v3", small=200_000, paper=1_000_000),
    _gym("Hopper-v5", "Hopper-v5", small=150_000, paper=1_000_000),
    _gym("HalfCheetah-v5", "HalfCheetah-v5", small=200_000, paper=1_000_000),
    _gym("Walker2d-v5", "Walker2d-v5", small=200_000, paper=1_000_000),
    _gym("Humanoid-v5", "Humanoid-v5", small=200_000, paper=1_000_000),
    # CleanRL's published Humanoid figure (716 +- 49 at 1M, 3 seeds) is on v4: the same run on v4
    # tells whether our v5 gap is the env version or our trainer (gymnasium 1.4 still ships v4)
    _gym("Humanoid-v4", "Humanoid-v4", small=200_000, paper=1_000_000),
    _gym("Pong", "ALE/Pong-v5", small=1_000_000, paper=10_000_000, smoke=64, smoke_args=_SMOKE_ATARI),
    # the generic-spaces suites: third-party envs whose spaces ppobr did not take before
    # (`pip install 'ppobr[envs]'`); small budgets sized for 2 cores, each task's peers beside it
    _gym("DoorKey-5x5", "minigrid:MiniGrid-DoorKey-5x5-v0", small=100_000, paper=500_000,
         args=("--obs-keys", "image,direction")),
    _gym("PointMaze-UMaze-dense", "gymnasium_robotics:PointMaze_UMazeDense-v3", small=100_000, paper=1_000_000),
    _gym("PositionOnlyCartPole", "popgym:popgym-PositionOnlyCartPoleEasy-v0", small=100_000, paper=500_000),
    _gym("MaskedChoice", "benchmarks.generic_envs:MaskedChoice-v0", small=30_000, paper=100_000),
    dataclasses.replace(_gym("CarRacing", "CarRacing-v3", small=50_000, paper=1_000_000),
                        seeds={"smoke": 1, "small": 1, "paper": 3}),
    # multi-agent envs are named without their _vN: each run resolves the newest installed
    # version and records it (config.json, the summary); the manifest records package versions
    # paper scale (the marl-paper suite): 10 epochs per rollout, not the preset's 4. At the
    # preset the clip binds on about 1% of samples whatever the budget (simple_speaker_listener,
    # first 500k steps of a 1M run: 1.4%, falling; knights_archers_zombies over 150k: 0.9%),
    # so the threshold hardly matters; with 10 epochs per rollout (CleanRL's MuJoCo setting) it
    # binds on 3.4% in both (5% early), and differently per agent
    # (benchmarks/results/marl-paper/clip_probe.json)
    Task("simple_spread", "marl", "mpe2.simple_spread",
         {"smoke": 512, "small": 60_000, "paper": 1_000_000}, {"smoke": 1, "small": 3, "paper": 5},
         ("--env-kwargs", '{"N": 3, "max_cycles": 25}', "--gamma", "0.95"), _SMOKE_MARL,
         _MARL_PAPER_ARGS),
    # heterogeneous agents: the speaker and the listener differ in observation and action spaces
    Task("simple_speaker_listener", "marl", "mpe2.simple_speaker_listener",
         {"smoke": 512, "small": 100_000, "paper": 1_000_000}, {"smoke": 1, "small": 3, "paper": 5},
         ("--gamma", "0.95"), _SMOKE_MARL, _MARL_PAPER_ARGS),
    # agents die (a zombie reaching one, or the wall); archers and knights act differently
    Task("knights_archers_zombies", "marl", "pettingzoo.butterfly.knights_archers_zombies",
         {"smoke": 512, "small": 100_000, "paper": 500_000}, {"smoke": 1, "small": 3, "paper": 5},
         (), _SMOKE_MARL, _MARL_PAPER_ARGS),
    Task("multiwalker", "marl", "pettingzoo.sisl.multiwalker",
         {"smoke": 512, "small": 30_000, "paper": 2_000_000}, {"smoke": 1, "small": 3, "paper": 5},
         ("--no-share-parameters",), _SMOKE_MARL),
    # lm-arith starts from a policy that is already right on every prompt greedily (900 warm-up
    # steps) and samples at TRL's defaults (0.7 PPO, 1.0 GRPO): it saturates, kept as run.
    Task("lm-arith", "lm", "ppobr_trl.toy", {"smoke": 2, "small": 40, "paper": 300},
         {"smoke": 1, "small": 3, "paper": 5}),
    # lm-arith-cold: 500 warm-up steps (greedy accuracy 0.54, sampled reward ~0.23) and both
    # families sample at temperature 1.0, so there is room to learn and the families compare
    Task("lm-arith-cold", "lm", "ppobr_trl.toy", {"smoke": 2, "small": 200, "paper": 600},
         {"smoke": 1, "small": 5, "paper": 5}, ("--warmup-steps", "500", "--temperature", "1.0")),
    # lm-add2: two-digit addition, graded credit (fraction of the three answer digits right),
    # fixed-length answers (every method generates 3 tokens per completion), temperature 1.0 for
    # both families, no dropout in GRPO (TRL's PPO never has it). 600 warm-up steps: greedy
    # exact accuracy 0.58, sampled reward about 0.6, so groups have a reward spread and the
    # carry into the tens digit is still to learn. small: 300 iterations, about 35 min at --jobs 2.
    Task("lm-add2", "lm", "ppobr_trl.toy", {"smoke": 2, "small": 300, "paper": 1000},
         {"smoke": 1, "small": 5, "paper": 5},
         ("--task", "add2", "--warmup-steps", "600", "--temperature", "1.0", "--disable-dropout")),
    # lm-add2 on a 32,016-token vocabulary (the tiny model's own 16 plus 32,000 unused): does the
    # per-token threshold move on a realistic log V (10.4 nats)? One seed per normaliser.
    # lm-rlhf: RL against a learned reward model (benchmarks/rlhf_task.py): SFT with TRL's
    # SFTTrainer, a reward model from TRL's RewardTrainer on preference pairs ranked by the hidden
    # gold rule (held-out pair accuracy 0.868), proxy / gold / KL-to-reference probed every 10
    # iterations. lr 5e-5 (3e-4 collapses gold within 10 iterations), PPO KL coefficient 0.1.
    Task("lm-rlhf", "lm", "ppobr_trl.rlhf_toy", {"smoke": 2, "small": 300, "paper": 1000},
         {"smoke": 1, "small": 5, "paper": 5},
         ("--task", "rlhf", "--learning-rate", "5e-5", "--kl-coef", "0.1")),
    # lm-rlhf-hot: the same at lr 3e-4 (the other LM tasks' rate), 150 iterations: the reward
    # model is over-optimised hard and fast, and the clip acts far more often
    Task("lm-rlhf-hot", "lm", "ppobr_trl.rlhf_toy", {"smoke": 2, "small": 150, "paper": 600},
         {"smoke": 1, "small": 5, "paper": 5},
         ("--task", "rlhf", "--learning-rate", "3e-4", "--kl-coef", "0.1")),
    Task("lm-add2-vocab32k", "lm", "ppobr_trl.toy", {"smoke": 2, "small": 150, "paper": 300},
         {"smoke": 1, "small": 1, "paper": 3},
         ("--task", "add2", "--warmup-steps", "600", "--temperature", "1.0", "--disable-dropout",
          "--pad-vocab", "32000")),
    # lm-pretrained: SmolLM2-135M-Instruct (the model PyPI ships; ppobr_trl.load_pretrained),
    # chat-formatted addition with operands 10-30, held-out exact accuracy before and after
    # (benchmarks/lm_pretrained.py). An iteration is one generation batch; GRPO reuses each for
    # 2 passes so its clip acts. small: 30 iterations, about 25-45 min a run on 2 shared cores.
    Task("lm-pretrained", "lm", "ppobr_trl.chat_arith", {"smoke": 1, "small": 30, "paper": 100},
         {"smoke": 1, "small": 3, "paper": 5}, ("--task", "pretrained")),
]}


@dataclass(frozen=True)
class Suite:
    name: str
    tasks: tuple[str, ...]
    methods: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """task kind -> method names run on every task of that kind."""
    description: str = ""


SWEEP_METHODS = ("ppo", *(m for m in GYM_METHODS if m.startswith("ppobr-tau")))
MARL_PPOBR = tuple(m for m in MARL_METHODS if m in ("ippo", "mappo") or "-ppobr-" in m)
"""The multi-agent methods of the paper's question: constant vs shared vs per-agent PPO-BR."""
CONSTANT_GRID: dict[str, dict[str, float]] = {"gym": {"ppo-0.1": 0.1, "ppo": 0.2, "ppo-wide": 0.276, "ppo-0.3": 0.3}}
"""Per trainer family, the constant clips (method -> epsilon) that "the best constant" is chosen
from: every adaptive rule of the family (role treatment or alternative) is also tested against
the best of them on each task (``benchmarks.report``)."""
TRUST_REGION = ("ppo-0.1", "ppo-0.3", "kl-target", "clip-higher", "dual-clip")
"""Beyond PPO-BR: the trust-region rules and the constants that make the best constant a grid."""
_ALL_GYM = tuple(m for m in GYM_METHODS if m not in SWEEP_METHODS[1:] and m not in TRUST_REGION)
SUITES: dict[str, Suite] = {s.name: s for s in [
    Suite("paper", ("CartPole-v1", "LunarLander-v3", "Hopper-v5", "HalfCheetah-v5", "Walker2d-v5",
                    "Humanoid-v5", "Pong"),
          {"gym": _ALL_GYM}, "the paper's six control tasks and Pong, every single-agent method"),
    Suite("control", ("CartPole-v1", "LunarLander-v3", "Hopper-v5"), {"gym": _ALL_GYM},
          "the control tasks that fit a 2-core machine at the small scale"),
    Suite("sweep", ("CartPole-v1", "Hopper-v5", "Walker2d-v5"), {"gym": SWEEP_METHODS},
          "PPO-BR's open points: tau in (0.05, 0.2, 0.5, 1) x window in (5, 10, 20), and PPO"),
    Suite("paper-mujoco", ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Humanoid-v5"),
          {"gym": ("ppo", "ppobr-plateau", "ppo-wide", "ppobr-progress", "entropy-only", "reward-only",
                   "anneal", "kl-ppo", "ppo-0.1", "ppo-0.3", "kl-target", "clip-higher", "dual-clip")},
          "the paper's MuJoCo tasks at 1M steps (--scale paper): the headline methods with --seeds 10, "
          "the rest with --seeds 3, into one results directory; the trust-region rules and the "
          "constants 0.1 / 0.3 with --seeds 10"),
    Suite("trust-region", ("CartPole-v1", "Hopper-v5"), {"gym": ("ppo", "ppo-wide", *TRUST_REGION)},
          "beyond PPO-BR, small scale: kl-target, clip-higher, dual-clip against the constant grid "
          "0.1, 0.2, 0.276, 0.3 (the paper scale runs in paper-mujoco)"),
    Suite("humanoid-v4", ("Humanoid-v4",), {"gym": ("ppo",)},
          "PPO on Humanoid-v4 at 1M steps, 3 seeds (--scale paper --seeds 3): beside CleanRL's "
          "published v4 716 +- 49, is the Humanoid-v5 gap the env version or ours?"),
    Suite("learning", ("CartPole-v1", "Hopper-v5"), {"gym": ("ppo", "ppobr-plateau")},
          "ppobr vs CleanRL's reference returns (use with --scale paper: 500k / 1M steps)"),
    Suite("marl", ("simple_spread", "multiwalker"), {"marl": MARL_PPOBR},
          "multi-agent: constant vs shared vs per-agent PPO-BR, IPPO and MAPPO"),
    Suite("marl-paper", ("simple_speaker_listener", "knights_archers_zombies", "simple_spread"),
          {"marl": tuple(MARL_METHODS)},
          "multi-agent where agents differ (heterogeneous spaces; agents that die) and simple_spread "
          "at 1M steps: IPPO and MAPPO, constant vs shared vs per-agent PPO-BR, 10 epochs per "
          "rollout (--scale paper)"),
    Suite("lm", ("lm-arith", "lm-arith-cold"),
          {"lm": ("trl-ppo", "ppobr-ppo", "ppobr-ppo-token", "grpo", "grpo-ppobr", "grpo-ppobr-token")},
          "language models: TRL PPO vs PPO-BR PPO (scalar, token), GRPO vs GRPO + PPO-BR"),
    Suite("lm-vocab", ("lm-add2-vocab32k",),
          {"lm": ("grpo-ppobr-token", "grpo-ppobr-token-logv")},
          "the token normaliser on a 32k vocabulary: relative to the initial entropy vs log V"),
    Suite("lm-rlhf", ("lm-rlhf",),
          {"lm": ("trl-ppo", "ppobr-ppo", "ppobr-ppo-token", "grpo", "grpo-ppobr", "grpo-ppobr-token")},
          "RLHF against a learned reward model: proxy vs gold reward (over-optimisation), TRL PPO vs "
          "PPO-BR PPO (scalar, token), GRPO vs GRPO + PPO-BR (scalar, token)"),
    Suite("lm-rlhf-hot", ("lm-rlhf-hot",),
          {"lm": ("trl-ppo", "ppobr-ppo", "ppobr-ppo-token", "grpo", "grpo-ppobr", "grpo-ppobr-token", "grpo-wide",
                  "grpo-token-prob")},
          "lm-rlhf at learning rate 3e-4: hard over-optimisation of the learned reward; with GRPO at a "
          "constant 0.276 (PPO-BR's starting threshold) and the per-token rule from the old token probability"),
    Suite("lm-add2", ("lm-add2",),
          {"lm": ("trl-ppo", "ppobr-ppo", "ppobr-ppo-token", "grpo", "dapo", "gspo", "grpo-ppobr",
                  "grpo-ppobr-token", "grpo-wide", "grpo-token-prob")},
          "language models, a task that separates methods: TRL PPO, PPO-BR PPO (scalar, token), "
          "GRPO, DAPO clip-higher, GSPO, GRPO + PPO-BR (scalar, token), GRPO at a constant 0.276, "
          "the per-token rule from the old token probability"),
]}
SUITES["lm-pretrained"] = Suite(
    "lm-pretrained", ("lm-pretrained",),
    {"lm": ("grpo", "grpo-ppobr", "grpo-ppobr-token", "dapo", "grpo-wide", "grpo-token-prob", "trl-ppo",
            "ppobr-ppo")},
    "a real pretrained instruct model (SmolLM2-135M-Instruct): GRPO, GRPO + PPO-BR (scalar, token), "
    "DAPO, GRPO with a constant 0.276 clip, GRPO with per-token bounds from the old token probability, "
    "TRL PPO and PPO + PPO-BR; held-out exact accuracy")
SUITES.update({s.name: s for s in [
    Suite("generic-dict", ("DoorKey-5x5", "PointMaze-UMaze-dense"),
          {"gym": ("ppo", "ppobr-plateau", "ppo-sb3hp", "sb3-ppo")},
          "Dict observations (an image and a direction; a goal-conditioned maze): ppobr's encoders against "
          "SB3's MultiInputPolicy, and PPO-BR against PPO"),
    Suite("generic-memory", ("PositionOnlyCartPole",),
          {"gym": ("ppo", "ppo-lstm", "ppobr-lstm", "sb3-recurrent-ppo")},
          "a partially observed task: ppobr's LSTM policy against its MLP and sb3-contrib's RecurrentPPO"),
    Suite("generic-masked", ("MaskedChoice",),
          {"gym": ("ppo", "ppo-unmasked", "ppobr-plateau", "ppo-sb3hp", "sb3-maskable-ppo")},
          "action masks (action_masks()): masked against unmasked PPO and sb3-contrib's MaskablePPO"),
    Suite("generic-pixels", ("CarRacing",), {"gym": ("ppo", "sb3-ppo")},
          "pixels outside Atari: CarRacing-v3 through the CNN encoder, one seed"),
]})
SUITES["all"] = Suite("all", SUITES["paper"].tasks + SUITES["marl"].tasks + SUITES["lm"].tasks,
                      {"gym": _ALL_GYM, "marl": tuple(MARL_METHODS), "lm": tuple(LM_METHODS)},
                      "everything")


@dataclass(frozen=True)
class RunSpec:
    suite: str
    scale: str
    task: Task
    method: Method
    seed: int

    @property
    def run_id(self) -> str:
        return f"{self.task.name}/{self.method.name}/seed{self.seed}"

    def command(self, run_dir: str) -> list[str]:
        t, m = self.task, self.method
        budget = str(t.budgets[self.scale])
        extra = list(t.args) + (list(t.smoke_args) if self.scale == "smoke" else []) + (
            list(t.paper_args) if self.scale == "paper" else [])
        if m.runner == "sb3":  # the peer takes the task's env flags and ignores ppobr's own
            return ["python", "-m", "benchmarks.peers", *m.args, "--env", t.env, "--total-timesteps", budget,
                    "--seed", str(self.seed), "--run-dir", run_dir, *extra]
        if t.kind == "gym":
            return ["ppobr", "train", "--env", t.env, *m.args, "--total-timesteps", budget,
                    "--seed", str(self.seed), "--run-dir", run_dir, "--no-progress", *extra]
        if t.kind == "marl":
            return ["ppobr", "train-marl", "--env", t.env, *m.args, "--total-timesteps", budget,
                    "--seed", str(self.seed), "--run-dir", run_dir, "--no-progress", *extra]
        return ["python", "-m", "benchmarks.lm_task", *m.args, "--iterations", budget,
                "--seed", str(self.seed), "--run-dir", run_dir, *extra]

    def to_dict(self) -> dict[str, Any]:
        return {"suite": self.suite, "scale": self.scale, "task": self.task.name,
                "task_kind": self.task.kind, "method": self.method.name, "seed": self.seed}


def get_suite(name: str) -> Suite:
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; choose one of {sorted(SUITES)}")
    return SUITES[name]


def expand(suite_name: str, scale: str, tasks: list[str] | None = None,
           methods: list[str] | None = None, seeds: int | None = None,
           seed_start: int = 1) -> list[RunSpec]:
    """Every (task, method, seed) of a suite at a scale, optionally filtered; seeds run
    ``seed_start`` ... ``seed_start + count - 1`` (fresh seeds for a pre-registered re-test)."""
    if seed_start < 1:
        raise ValueError(f"seed_start={seed_start}: seeds are numbered from 1; pass --seed-start 1 or more")
    suite = get_suite(suite_name)
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; choose one of {SCALES}")
    for t in tasks or []:
        if t not in suite.tasks:
            raise ValueError(f"unknown task {t!r} for suite {suite_name!r}; choose from {list(suite.tasks)}")
    suite_methods = {m for ms in suite.methods.values() for m in ms}
    for m in methods or []:
        if m not in suite_methods:
            raise ValueError(f"unknown method {m!r} for suite {suite_name!r}; choose from {sorted(suite_methods)}")
    specs = []
    for tname in suite.tasks:
        if tasks and tname not in tasks:
            continue
        task = TASKS[tname]
        n_seeds = seeds if seeds is not None else task.seeds[scale]
        for mname in suite.methods.get(task.kind, ()):
            if methods and mname not in methods:
                continue
            for seed in range(seed_start, seed_start + n_seeds):
                specs.append(RunSpec(suite_name, scale, task, METHODS[mname], seed))
    return specs
