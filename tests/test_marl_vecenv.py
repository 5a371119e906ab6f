"""The alive-mask vectoriser: deaths, truncation, same-step autoreset, exact replay."""

import numpy as np
import pytest

from ppobr.checkpoint import CheckpointError
from ppobr.marl.envs import describe_env, load_env_factory
from ppobr.marl.vecenv import MultiAgentVecEnv


def toy(**kw):
    make = load_env_factory("ppobr.marl.toy", kw)
    return make, describe_env(make())


def test_agent_that_dies_is_masked_from_the_next_step_on():
    # agent_1 dies at its 3rd step (terminated there), the episode is truncated at step 5
    make, spec = toy(n_actions=[2, 3], max_cycles=5, die_at={"agent_1": 3})
    vec = MultiAgentVecEnv(make, 2, spec, seed=0)
    first = vec.reset()
    assert first.alive.all()
    alive, term, trunc, rew = [], [], [], []
    cur = first
    for _ in range(5):
        alive.append(cur.alive.copy())
        # agent_0 always plays its cue (reward 1), agent_1 always plays 0
        act = np.zeros((2, 2), np.int64)
        act[:, 0] = cur.obs[:, 0, :2].argmax(-1)
        cur = vec.step(act)
        term.append(cur.terminated)
        trunc.append(cur.truncated)
        rew.append(cur.reward)
    alive, term, trunc, rew = map(np.stack, (alive, term, trunc, rew))
    # the step it dies on still counts (it acted); from the next step it is masked out
    assert alive[:, :, 1].tolist() == [[True, True]] * 3 + [[False, False]] * 2
    assert alive[:, :, 0].all()
    assert term[:, :, 1].tolist() == [[False, False]] * 2 + [[True, True]] + [[False, False]] * 2
    assert not term[:, :, 0].any()
    # truncation on the last step for the agent still alive, never for the dead one
    assert trunc[4, :, 0].all() and not trunc[:4].any() and not trunc[:, :, 1].any()
    assert (rew[:, :, 0] == 1.0).all()
    assert (rew[3:, :, 1] == 0.0).all()  # dead steps carry no reward
    # the episode ended on the last step: the copies were reset in the same call
    assert cur.reset_mask.all() and cur.alive.all()
    assert len(cur.episodes) == 2
    ep = cur.episodes[0]
    assert ep.length == 5 and ep.returns["agent_0"] == 5.0
    assert 0.0 <= ep.returns["agent_1"] <= 3.0
    # the truncated agent's final observation is the one the step reached, not the reset one
    assert cur.final_obs[:, 0, :2].sum(-1).tolist() == [1.0, 1.0]


def test_dead_agents_get_zero_observations():
    make, spec = toy(n_actions=[2, 3], max_cycles=6, die_at={"agent_1": 1})
    vec = MultiAgentVecEnv(make, 1, spec, seed=3)
    vec.reset()
    step = vec.step(np.zeros((1, 2), np.int64))
    assert not step.alive[0, 1] and (step.obs[0, 1] == 0).all()
    assert step.obs[0, 0].sum() == 1.0


def test_centralised_state_and_fallback_to_concatenated_observations():
    make = load_env_factory("mpe2.simple_spread")
    spec = describe_env(make())
    vec = MultiAgentVecEnv(make, 2, spec, seed=0, with_state=True)
    s = vec.reset()
    assert s.state.shape == (2, 54)
    np.testing.assert_array_equal(s.state[0], np.asarray(vec.envs[0].state(), np.float32))


def test_env_without_state_gives_the_critic_all_observations():
    make, spec = toy(n_actions=[2, 3], obs_dims=[4, 3], has_state=False, die_at={"agent_1": 1})
    assert spec.state_dim is None and spec.critic_state_dim == 7
    vec = MultiAgentVecEnv(make, 1, spec, seed=0, with_state=True)
    s = vec.reset()
    np.testing.assert_array_equal(s.state[0], np.concatenate([s.obs[0, 0, :4], s.obs[0, 1, :3]]))
    s = vec.step(np.zeros((1, 2), np.int64))  # agent_1 is gone: its part of the state is zeros
    assert (s.state[0, 4:] == 0).all() and s.state[0, :4].sum() == 1.0


def kaz_vec(seed=0):
    make = load_env_factory("pettingzoo.butterfly.knights_archers_zombies", {"max_cycles": 120})
    spec = describe_env(make())
    return MultiAgentVecEnv(make, 2, spec, seed=seed, with_state=True), spec


def test_snapshot_restore_replays_envs_exactly_through_deaths():
    vec, spec = kaz_vec()
    rng = np.random.default_rng(0)
    vec.reset()
    for _ in range(150):  # past an episode end (120 cycles) and, usually, some deaths
        vec.step(rng.integers(0, 6, size=(2, 4)))
    snap = vec.snapshot()
    future_actions = rng.integers(0, 6, size=(40, 2, 4))
    ref = [vec.step(a) for a in future_actions]

    other, _ = kaz_vec(seed=123)  # a different seed: everything must come from the snapshot
    other.restore(snap)
    for a, r in zip(future_actions, ref):
        s = other.step(a)
        np.testing.assert_array_equal(s.obs, r.obs)
        np.testing.assert_array_equal(s.alive, r.alive)
        np.testing.assert_array_equal(s.reward, r.reward)
        np.testing.assert_array_equal(s.state, r.state)


def test_restore_refuses_a_snapshot_that_does_not_replay():
    vec, _ = kaz_vec()
    vec.reset()
    for _ in range(5):
        vec.step(np.ones((2, 4), np.int64))
    snap = vec.snapshot()
    snap["copies"][0]["obs"] = snap["copies"][0]["obs"] + 1.0
    other, _ = kaz_vec()
    with pytest.raises(CheckpointError, match="not deterministic"):
        other.restore(snap)


@pytest.mark.parametrize("path,kwargs", [
    ("mpe2.simple_spread", {}),
    ("pettingzoo.sisl.multiwalker", {"max_cycles": 60}),
    ("pettingzoo.butterfly.knights_archers_zombies", {"max_cycles": 150}),
])
def testlean_aec_step_gives_the_wrappers_transitions(path, kwargs):
    """The lean step must reproduce PettingZoo's aec_to_parallel wrapper exactly."""
    make = load_env_factory(path, kwargs)
    spec = describe_env(make())
    rng = np.random.default_rng(0)
    if spec.discrete:
        actions = rng.integers(0, spec.max_action_dim, size=(200, 2, spec.num_agents))
    else:
        actions = rng.uniform(-1, 1, size=(200, 2, spec.num_agents, spec.max_action_dim)).astype(np.float32)
    lean = MultiAgentVecEnv(make, 2, spec, seed=5, with_state=True, lean_aec_step=True)
    plain = MultiAgentVecEnv(make, 2, spec, seed=5, with_state=True, lean_aec_step=False)
    from pettingzoo.utils.conversions import aec_to_parallel_wrapper

    assert type(lean.envs[0]) is aec_to_parallel_wrapper  # the lean path is really taken
    lean.reset(), plain.reset()
    ends = 0
    for a in actions:
        x, y = lean.step(a), plain.step(a)
        for field in ("obs", "alive", "state", "reward", "terminated", "truncated", "final_obs"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field), err_msg=field)
        ends += len(x.episodes)
        assert [e.returns for e in x.episodes] == [e.returns for e in y.episodes]
    assert ends >= 1  # the comparison went through at least one episode end


def test_lean_step_goes_past_the_checking_wrappers_and_makes_their_checks(monkeypatch):
    """The lean step skips PettingZoo's OrderEnforcing / AssertOutOfBounds / ClipOutOfBounds
    wrappers; the vectoriser then refuses what they would have refused."""
    from pettingzoo.utils.wrappers import (
        AssertOutOfBoundsWrapper,
        OrderEnforcingWrapper,
    )

    def never(self, action):
        raise AssertionError("the lean step went through a checking wrapper")

    monkeypatch.setattr(AssertOutOfBoundsWrapper, "step", never)
    monkeypatch.setattr(OrderEnforcingWrapper, "step", never)
    make = load_env_factory("mpe2.simple_spread", {})
    spec = describe_env(make())
    vec = MultiAgentVecEnv(make, 2, spec, seed=0)
    vec.reset()
    vec.step(np.full((2, 3), 4))
    with pytest.raises(ValueError, match=r"action 5 of agent 'agent_1' \(env copy 1\) is outside Discrete\(5\)"):
        vec.step(np.array([[0, 1, 2], [0, 5, 0]]))
    with pytest.raises(ValueError, match="outside Discrete"):
        vec.step(np.array([[0, -1, 2], [0, 0, 0]]))


def test_non_finite_continuous_actions_are_refused():
    make = load_env_factory("pettingzoo.sisl.multiwalker", {})
    spec = describe_env(make())
    vec = MultiAgentVecEnv(make, 2, spec, seed=0)
    vec.reset()
    actions = np.zeros((2, spec.num_agents, spec.max_action_dim), np.float32)
    vec.step(actions + 5.0)  # out of bounds: clipped, as PettingZoo's ClipOutOfBoundsWrapper does
    actions[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"agent 'walker_2' \(env copy 1\) got a non-finite action"):
        vec.step(actions)


def test_dead_agents_actions_are_sent_as_zero_and_replayed():
    make, spec = toy(n_actions=[2, 3], max_cycles=6, die_at={"agent_1": 1})
    vec = MultiAgentVecEnv(make, 1, spec, seed=0)
    vec.reset()
    vec.step(np.array([[1, 2]]))  # agent_1 acts once, then is dead
    vec.step(np.array([[1, 2]]))  # its action now is ignored
    assert [h.tolist() for h in vec._history[0]] == [[1, 2], [1, 0]]
