"""The generic-spaces suites: their env, their peers' run directories and their commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.generic_envs import IllegalActionError, MaskedChoiceEnv
from benchmarks.suites import expand


def test_masked_choice_raises_only_for_an_agent_that_read_the_mask():
    env = MaskedChoiceEnv(n=5, n_illegal=3, ep_length=4)
    target, _ = env.reset(seed=0)
    legal = env.action_masks()
    assert legal[target] and legal.sum() == 2
    illegal = int(np.flatnonzero(~legal)[0])
    with pytest.raises(IllegalActionError, match=f"action {illegal} is illegal"):
        env.step(illegal)
    target, _ = env.reset(seed=0)
    illegal = int(np.flatnonzero(~env._legal)[0])  # an agent that never asked for the mask
    _, reward, *_ = env.step(illegal)
    assert reward == -1.0
    _, reward, *_ = env.step(env._target)
    assert reward == 1.0


def test_masked_choice_can_hide_its_mask():
    from ppobr.spaces.masks import mask_source

    env = MaskedChoiceEnv(mask=False)
    assert mask_source(env.observation_space, env) is None
    assert mask_source(env.observation_space, MaskedChoiceEnv()) == "env"


def test_masked_choice_is_seeded():
    a, b = MaskedChoiceEnv(), MaskedChoiceEnv()
    assert a.reset(seed=3)[0] == b.reset(seed=3)[0]
    assert (a.action_masks() == b.action_masks()).all()


def test_generic_suites_run_peers_through_benchmarks_peers():
    specs = expand("generic-masked", "small")
    peer = next(s for s in specs if s.method.name == "sb3-maskable-ppo")
    assert peer.command("D")[:4] == ["python", "-m", "benchmarks.peers", "--algo"]
    ours = next(s for s in specs if s.method.name == "ppo")
    assert ours.command("D")[:2] == ["ppobr", "train"]
    assert len(expand("generic-pixels", "small")) == 2  # one seed each


def test_a_peer_run_writes_a_ppobr_run_directory(tmp_path):
    pytest.importorskip("sb3_contrib")
    from benchmarks.peers import main

    assert main(["--algo", "maskable-ppo", "--env", "benchmarks.generic_envs:MaskedChoice-v0",
                 "--total-timesteps", "128", "--seed", "2", "--run-dir", str(tmp_path), "--no-progress"]) == 0
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["kind"] == "sb3" and cfg["policy"] == "MlpPolicy" and cfg["ignored_flags"] == ["--no-progress"]
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows and rows[-1]["global_step"] >= 128 and rows[-1]["episode_return_last100"] is not None


def test_ppobr_trains_on_it_masked_and_unmasked():
    """A Discrete observation whose episodes are truncated (the final observation an int) and
    the mask from action_masks(): the masked run never takes an illegal action (it would raise)."""
    from ppobr.ppo import PPOConfig, PPOTrainer

    for kwargs in ('{"ep_length": 8}', '{"ep_length": 8, "mask": false}'):
        tr = PPOTrainer(PPOConfig(env="benchmarks.generic_envs:MaskedChoice-v0", env_kwargs=kwargs, num_envs=2,
                                  num_steps=32, total_timesteps=128, progress=False, tensorboard=False))
        try:
            assert len(tr.train()) == 2
        finally:
            tr.close()


def test_generic_speed_times_each_method_against_its_tasks_peer_at_the_same_steps():
    from benchmarks.generic_speed import DEFAULT_METHODS, STEPS, pairs

    found = {(t, m): (peer, a, b) for t, m, peer, a, b in pairs()}
    for task, methods in DEFAULT_METHODS.items():
        for m in methods:
            peer, ours, theirs = found[(task, m)]
            assert peer.startswith("sb3-") and ours[0] == "ppobr" and theirs[:3] == ["python", "-m", "benchmarks.peers"]
            for cmd in (ours, theirs):
                assert cmd[cmd.index("--total-timesteps") + 1] == str(STEPS[task])
    assert found[("PositionOnlyCartPole", "ppo-lstm")][0] == "sb3-recurrent-ppo"
    assert found[("MaskedChoice", "ppo")][0] == "sb3-maskable-ppo"
