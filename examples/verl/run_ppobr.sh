#!/usr/bin/env bash
# PPO with a critic and PPO-BR's threshold on verl, one GPU: SmolLM2-135M-Instruct (or any local
# causal-LM folder, MODEL=...) on chat addition with a rule reward. verl's own config style:
# verl's ppo_trainer.yaml and Hydra overrides; ppobr adds the +ppobr group and loss_mode=ppobr.
#
#   python examples/verl/prepare.py --out ~/data/ppobr_verl        # in ppobr's environment
#   bash examples/verl/run_ppobr.sh [more overrides ...]            # in verl's (bash .ci/verl DIR)
#
# Untested on a GPU: no GPU was lent while it was written. The CPU checks in
# tests/test_verl_example.py compose this exact command line with verl's config, run verl's
# validate_config and ppobr's checks on it, and read the data through verl's dataset and reward
# loader; generation needs vLLM (or SGLang), which needs a GPU.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
DATA="${DATA:-$HOME/data/ppobr_verl}"
MODEL="${MODEL:-$DATA/model}"
SCHEDULE="${SCHEDULE:-ppobr}"       # what `ppobr train --schedule` takes; 0.2 gives verl's PPO
EXPERIMENT="${EXPERIMENT:-smollm2_arith}"   # verl's checkpoints go to checkpoints/ppobr_verl/$EXPERIMENT
export VERL_USE_EXTERNAL_MODULES="ppobr_verl.worker${VERL_USE_EXTERNAL_MODULES:+,$VERL_USE_EXTERNAL_MODULES}"
export PYTHONPATH="$HERE/../../integrations${PYTHONPATH:+:$PYTHONPATH}"

python -m ppobr_verl.main \
    trainer.use_v1=False \
    actor_rollout_ref.actor.policy_loss.loss_mode=ppobr \
    "+ppobr.schedule='$SCHEDULE'" \
    +ppobr.entropy_normaliser=initial \
    algorithm.adv_estimator=gae \
    algorithm.kl_ctrl.kl_coef=0.001 \
    data.train_files="$DATA/train.parquet" \
    data.val_files="$DATA/test.parquet" \
    data.train_batch_size=64 \
    data.max_prompt_length=64 \
    data.max_response_length=32 \
    actor_rollout_ref.model.path="$MODEL" \
    actor_rollout_ref.actor.optim.lr=1e-6 \
    actor_rollout_ref.actor.ppo_mini_batch_size=32 \
    actor_rollout_ref.actor.ppo_micro_batch_size_per_gpu=16 \
    actor_rollout_ref.rollout.name=vllm \
    actor_rollout_ref.rollout.tensor_model_parallel_size=1 \
    actor_rollout_ref.rollout.gpu_memory_utilization=0.4 \
    actor_rollout_ref.rollout.log_prob_micro_batch_size_per_gpu=16 \
    actor_rollout_ref.ref.log_prob_micro_batch_size_per_gpu=16 \
    critic.model.path="$MODEL" \
    critic.optim.lr=1e-5 \
    critic.ppo_micro_batch_size_per_gpu=16 \
    reward.custom_reward_function.path="$HERE/reward.py" \
    reward.custom_reward_function.name=compute_score \
    trainer.n_gpus_per_node=1 \
    trainer.nnodes=1 \
    trainer.logger='["console"]' \
    trainer.project_name=ppobr_verl \
    trainer.experiment_name="$EXPERIMENT" \
    trainer.total_epochs=2 \
    trainer.save_freq=20 \
    trainer.test_freq=10 \
    "$@"
