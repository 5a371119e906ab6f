"""Multi-agent PPO over PettingZoo's Parallel API, with one PPO-BR threshold per agent.

    from ppobr.marl import MARLConfig, train
    trainer = train(MARLConfig(env="mpe2.simple_spread", algo="mappo", per_agent=True,
                               total_timesteps=200_000, run_dir="runs/spread"))

Pieces: :mod:`~ppobr.marl.config` (the dataclass and CLI flags), :mod:`~ppobr.marl.envs`
(finding an env by import path, describing its spaces), :mod:`~ppobr.marl.vecenv` (env copies
with alive masks), :mod:`~ppobr.marl.networks` (the fast path's shared or per-agent actors and
critics), :mod:`~ppobr.marl.spaces` and :mod:`~ppobr.marl.groups` (any other spaces: space
groups, masks, ``--policy lstm``), :mod:`~ppobr.marl.trainer` (the PPO loop),
:mod:`~ppobr.marl.evaluate` (``ppobr evaluate``).
"""

from ppobr.marl.config import MARLConfig
from ppobr.marl.envs import EnvSpec, check_parallel_api, describe_env, load_env_factory
from ppobr.marl.evaluate import MARLPolicy, evaluate_policy, evaluate_run, load_policy
from ppobr.marl.trainer import MARLTrainer, train
from ppobr.marl.vecenv import AgentNameError, MultiAgentVecEnv

__all__ = [
    "MARLConfig",
    "MARLTrainer",
    "train",
    "EnvSpec",
    "describe_env",
    "load_env_factory",
    "check_parallel_api",
    "MultiAgentVecEnv",
    "AgentNameError",
    "MARLPolicy",
    "load_policy",
    "evaluate_policy",
    "evaluate_run",
]
