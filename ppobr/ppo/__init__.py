"""Single-agent PPO / PPO-BR on Gymnasium environments."""

from ppobr.ppo.config import PRESETS, PPOConfig
from ppobr.ppo.evaluate import Policy, load_policy
from ppobr.ppo.population import PPOPopulation
from ppobr.ppo.trainer import PPOTrainer, RunExistsError, TrainingDivergedError

__all__ = ["PPOConfig", "PRESETS", "PPOTrainer", "PPOPopulation", "Policy", "load_policy", "RunExistsError",
           "TrainingDivergedError"]
