"""``--policy lstm``: the state resets at episode starts, the update replays whole env sequences
from the rollout's initial state (and sees what the rollout saw), the state is in checkpoints
and a resume is exact; options it cannot honour are one line each."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from ppobr.ppo import PPOConfig, PPOTrainer
from ppobr.spaces import space_plan
from ppobr.spaces.recurrent import RecurrentActorCritic

QUIET = dict(progress=False, tensorboard=False)


def _net(hidden: int = 8) -> RecurrentActorCritic:
    env = gym.make("CartPole-v1")
    plan = space_plan(env.observation_space, env.action_space)
    torch.manual_seed(0)
    return RecurrentActorCritic(plan.layout, plan.actions, hidden)


def test_the_rollout_step_and_the_sequence_replay_agree_with_resets():
    net = _net()
    B, T = 3, 6
    obs = torch.randn(B, T, 4)
    starts = torch.zeros(B, T)
    starts[:, 0] = 1
    starts[1, 3] = starts[2, 4] = 1  # episodes that end inside the rollout
    state0 = torch.randn(2, B, 8)  # a state carried over from the previous rollout
    state, logps, acts = state0, [], []
    for t in range(T):
        a, lp, _, _, state = net.act_value_recurrent(obs[:, t], state, starts[:, t])
        acts.append(a)
        logps.append(lp)
    logp, _, _ = net.evaluate_sequences(obs, torch.stack(acts, 1), starts, state0.transpose(0, 1))
    assert torch.allclose(logp, torch.stack(logps, 1), atol=1e-6)


def test_an_episode_start_forgets_the_state():
    net = _net()
    obs = torch.randn(2, 4)
    zero = net.initial_state(2)
    other = torch.randn(2, 2, 8)
    start = torch.ones(2)
    v_fresh = net.value_recurrent(obs, zero, start)
    assert torch.equal(net.value_recurrent(obs, other, start), v_fresh)
    assert not torch.allclose(net.value_recurrent(obs, other, torch.zeros(2)), v_fresh)


def test_minibatches_are_whole_env_sequences_from_the_rollouts_initial_state(tmp_path):
    cfg = PPOConfig(env="CartPole-v1", policy="lstm", lstm_hidden=16, num_envs=4, num_steps=32, num_minibatches=2,
                    total_timesteps=3 * 128, run_dir=str(tmp_path / "r"), **QUIET)
    tr = PPOTrainer(cfg)
    try:
        assert tr.cfg.update_path == "autograd" and tr.loss_settings().minibatch_size == 2  # env copies
        tr.train(max_iterations=1)
        before = tr.lstm_state.clone()
        assert before.abs().sum() > 0  # the state is carried over between rollouts
        work = tr.prepare()
        assert work.batch["obs"].shape[:2] == (4, 32) and work.batch["start"].shape == (4, 32)
        assert torch.equal(work.batch["state"], before.transpose(0, 1))
        # where an episode ended, the next step of that copy starts one
        done = work.buf.terminated | work.buf.truncated
        assert np.array_equal(work.buf.starts[1:], done[:-1])
    finally:
        tr.close()


def _rows(path):
    return [{k: v for k, v in json.loads(x).items() if k not in ("time_s", "steps_per_second", "schedule_time_s")}
            for x in path.read_text().splitlines()]


def test_a_resumed_lstm_run_equals_the_run_trained_straight(tmp_path):
    def cfg(run, total, resume=False):
        return PPOConfig(env="CartPole-v1", policy="lstm", lstm_hidden=16, num_envs=2, num_steps=64,
                         num_minibatches=2, total_timesteps=total, checkpoint_every=1, anneal_lr=False,
                         run_dir=str(tmp_path / run), resume=resume, **QUIET)

    straight = PPOTrainer(cfg("a", 4 * 128))
    straight.train()
    straight.close()
    first = PPOTrainer(cfg("b", 2 * 128))
    first.train()
    first.close()
    again = PPOTrainer(cfg("b", 4 * 128, resume=True))
    again.train()
    again.close()
    assert _rows(tmp_path / "a" / "metrics.jsonl") == _rows(tmp_path / "b" / "metrics.jsonl")


def test_lstm_takes_a_dict_observation():
    pytest.importorskip("minigrid")
    import minigrid  # noqa: F401

    tr = PPOTrainer(PPOConfig(env="MiniGrid-Empty-5x5-v0", obs_keys="image,direction", policy="lstm",
                              lstm_hidden=16, num_envs=2, num_steps=16, num_minibatches=2, total_timesteps=64, **QUIET))
    try:
        rows = tr.train()
        assert rows and type(tr.net).__name__ == "RecurrentActorCritic"
    finally:
        tr.close()


@pytest.mark.parametrize("kw, error", [
    (dict(compile=True), "cannot honour --compile"),
    (dict(seeds=(1, 2)), "one run per process"),
    (dict(num_envs=3, num_minibatches=2), "num_minibatches=2 must divide num_envs=3"),
    (dict(lstm_hidden=0), "lstm_hidden=0 is invalid"),
])
def test_what_lstm_cannot_honour_is_one_line(kw, error):
    with pytest.raises(ValueError, match=error):
        PPOConfig(env="CartPole-v1", policy="lstm", **kw)


def test_evaluate_runs_the_lstm_with_its_state(tmp_path):
    from ppobr.ppo import load_policy

    tr = PPOTrainer(PPOConfig(env="CartPole-v1", policy="lstm", lstm_hidden=8, num_envs=2, num_steps=32,
                              num_minibatches=2, total_timesteps=64, run_dir=str(tmp_path / "r"), **QUIET))
    tr.train()
    tr.close()
    policy = load_policy(tmp_path / "r")
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=0)
    a1 = policy.predict(obs, episode_start=True)
    assert policy._state is not None and a1 in (0, 1)
    policy.reset()
    assert policy._state is None
