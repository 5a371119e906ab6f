"""Per-agent PPO-BR on simple_spread: train MAPPO briefly, then evaluate and show each
agent's clipping threshold.

    python examples/marl_spread.py
"""

from ppobr.marl import MARLConfig, load_policy, train
from ppobr.marl.envs import load_env_factory
from ppobr.marl.evaluate import evaluate_policy

config = MARLConfig(
    env="mpe2.simple_spread",
    env_kwargs='{"N": 3}',
    algo="mappo",             # centralised critic on env.state(), value normalisation
    share_parameters=True,    # one policy with an agent-id input
    schedule="ppobr",         # PPO-BR, one schedule per agent:
    per_agent=True,           #   fed that agent's own entropy and returns
    gamma=0.95,
    total_timesteps=50_000,
    run_dir="runs/example-spread",
)
trainer = train(config)
for agent, eps in zip(trainer.spec.agents, trainer.epsilons().tolist()):
    print(f"{agent}: epsilon {eps:.4f}")

policy, cfg = load_policy("runs/example-spread")
result = evaluate_policy(policy, load_env_factory(cfg.env, cfg.env_kwargs_dict()),
                         episodes=20, seed=10_000, deterministic=False)
print(f"mean per-agent return over 20 episodes: {result['mean_return']:.2f} (random: about -27)")
