"""The numpy rollout policy computes what the torch networks compute: the same log-probs,
entropies and values, and samples from the same distributions."""

import numpy as np
import pytest
import torch

from ppobr.marl.envs import describe_env, load_env_factory
from ppobr.marl.networks import ActorCritic, NumpyActorCritic
from ppobr.marl.vecenv import MultiAgentVecEnv

CASES = {
    "spread-ippo-shared": ("mpe2.simple_spread", {}, False, True),
    "spread-mappo-separate": ("mpe2.simple_spread", {}, True, False),
    "multiwalker-mappo-shared": ("pettingzoo.sisl.multiwalker", {}, True, True),
    "multiwalker-ippo-separate": ("pettingzoo.sisl.multiwalker", {}, False, False),
    "toy-mixed-shared": ("ppobr.marl.toy", {"n_actions": [2, 5], "obs_dims": [3, 7]}, False, True),
    "toy-mixed-separate-mappo": ("ppobr.marl.toy", {"n_actions": [2, 5], "obs_dims": [3, 7]}, True, False),
}


def _rollout_inputs(path, kwargs, centralized, steps=6):
    make = load_env_factory(path, kwargs)
    spec = describe_env(make())
    vec = MultiAgentVecEnv(make, 3, spec, seed=0, with_state=centralized)
    cur = vec.reset()
    rng = np.random.default_rng(1)
    seen = []
    for _ in range(steps):
        seen.append(cur)
        if spec.discrete:
            a = rng.integers(0, np.asarray(spec.action_dims), size=(3, spec.num_agents))
        else:
            a = rng.uniform(-1, 1, size=(3, spec.num_agents, spec.max_action_dim))
        cur = vec.step(a)
    vec.close()
    return spec, seen


@pytest.mark.parametrize("name", CASES)
def test_numpy_policy_matches_the_torch_networks(name):
    path, kwargs, centralized, share = CASES[name]
    spec, steps = _rollout_inputs(path, kwargs, centralized)
    torch.manual_seed(0)
    net = ActorCritic(spec, centralized=centralized, share=share, hidden=16)
    with torch.no_grad():  # move every weight off its initial value (the output layers start tiny)
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    policy = NumpyActorCritic(net)
    rng = np.random.default_rng(0)
    for cur in steps:
        action, logp, ent = policy.act(cur.obs, rng)
        obs = torch.from_numpy(cur.obs)
        with torch.no_grad():
            t_logp, t_ent = net.evaluate_actions(obs, torch.from_numpy(np.asarray(action)))
            state = None if cur.state is None else torch.from_numpy(cur.state)
            t_value = net.value(net.critic_input(obs, state))
        np.testing.assert_allclose(logp, t_logp.numpy(), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(ent, t_ent.numpy(), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(policy.value(cur.obs, cur.state), t_value.numpy(), rtol=1e-4, atol=1e-4)
        if spec.discrete:
            assert all((action[:, i] < n).all() for i, n in enumerate(spec.action_dims))
        else:
            padding = ~net.action_valid.numpy()
            assert (action[:, padding] == 0).all()


def test_numpy_policy_samples_the_softmax():
    spec, steps = _rollout_inputs("ppobr.marl.toy", {"n_actions": [3, 5]}, False, steps=1)
    torch.manual_seed(0)
    net = ActorCritic(spec, centralized=False, share=True, hidden=8)
    with torch.no_grad():
        net.actor.net[-1].weight.mul_(200.0)  # a far-from-uniform policy
    policy = NumpyActorCritic(net)
    obs = np.repeat(steps[0].obs[:1], 20_000, axis=0)
    action, logp, _ = policy.act(obs, np.random.default_rng(0))
    with torch.no_grad():
        probs = torch.softmax(net._logits(torch.from_numpy(obs[:1])), -1)[0].numpy()
    for i, n in enumerate(spec.action_dims):
        freq = np.bincount(action[:, i], minlength=n) / len(obs)
        np.testing.assert_allclose(freq[:n], probs[i, :n], atol=0.015)
        assert freq[n:].sum() == 0  # masked actions are never drawn
        np.testing.assert_allclose(np.exp(logp[:, i]), probs[i, action[:, i]], rtol=1e-4)
