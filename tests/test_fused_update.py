"""The fast update (:mod:`ppobr.fast`, the path every single-agent MLP run takes) against autograd
through the reference math: ``StackedActorCritic.evaluate`` and the engine's loss terms, both
built from :mod:`ppobr.functional`; and the reference network against the ordinary modules."""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import pytest
import torch

from ppobr.engine import LossSettings, autograd_terms, update_members
from ppobr.learners import StackedLearner
from ppobr.objectives import ClipObjective, DualClipObjective, KLPenaltyObjective
from ppobr.ppo.networks import MLPActorCritic

OBS_DIM = 5


def _learner(discrete: bool, K: int, seed: int = 0) -> StackedLearner:
    torch.manual_seed(seed)
    space = gym.spaces.Discrete(3) if discrete else gym.spaces.Box(-1.0, 1.0, (2,))
    nets = [MLPActorCritic(OBS_DIM, space, (16, 16)) for _ in range(K)]
    learner = StackedLearner(nets, 3e-4)
    with torch.no_grad():  # away from the initialisation's near-zero heads, and a real log-std
        learner.net.flat.add_(0.3 * torch.randn_like(learner.net.flat))
    return learner


def _part(learner: StackedLearner, K: int, n: int, discrete: bool) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(K, n, OBS_DIM, generator=g)
    act = torch.randint(0, 3, (K, n), generator=g) if discrete else torch.randn(K, n, 2, generator=g)
    with torch.no_grad():
        logp, _, value = learner.net.evaluate(obs, act)
    # old log-probs spread around the new ones, so that the clip binds on some samples both ways
    return {"obs": obs, "act": act, "logp": logp + 0.4 * torch.randn(K, n, generator=g),
            "value": value + 0.3 * torch.randn(K, n, generator=g),
            "adv": torch.randn(K, n, generator=g), "ret": torch.randn(K, n, generator=g)}


def _settings(value_clip, ent_coef, epochs=1, minibatch=64):
    return LossSettings(update_epochs=epochs, minibatch_size=minibatch, norm_adv=True, ent_coef=ent_coef,
                        vf_coef=0.5, max_grad_norm=0.5, value_clip=value_clip, target_kl=None)


@pytest.mark.parametrize("discrete", [False, True], ids=["gaussian", "categorical"])
@pytest.mark.parametrize("K", [1, 3])
@pytest.mark.parametrize("value_clip,ent_coef", [(None, 0.0), (0.2, 0.01)])
@pytest.mark.parametrize("objective, high", [(ClipObjective(), None), (KLPenaltyObjective(beta=0.7), None),
                                             (DualClipObjective(1.5), None), (ClipObjective(), 0.35)],
                         ids=["clip", "kl", "dual-clip", "clip-higher"])
def test_loss_and_grad_match_autograd(discrete, K, value_clip, ent_coef, objective, high):
    learner = _learner(discrete, K)
    part = _part(learner, K, 64, discrete)
    adv = part["adv"]
    coef = torch.tensor([0.1, 0.2, 0.3][:K]).unsqueeze(1)  # each member its own threshold
    settings = _settings(value_clip, ent_coef)

    coef_high = None if high is None else torch.full_like(coef, high)
    terms, grad = learner.loss_and_grad(part, adv, coef, objective, settings, coef_high)
    ref = autograd_terms(learner, part, adv, coef, objective, settings, None, coef_high)[0]
    learner.net.flat.grad = None
    ref[0].sum().backward()
    want = learner.net.flat.grad

    if isinstance(objective, ClipObjective):
        assert 0.05 < float(ref[5].mean()) < 0.95, "the test should make the clip bind on some samples"
    names = ("loss", "policy", "value", "entropy", "approx_kl", "clip_fraction", *objective.extra_stats)
    assert len(terms) == len(ref) == len(names)
    for name, got, exp in zip(names, terms, ref):
        torch.testing.assert_close(got, exp.detach(), rtol=1e-6, atol=1e-7, msg=name)
    assert grad.shape == want.shape
    # the same gradient up to float rounding: every entry, relative to the row's largest
    scale = want.abs().amax(1, keepdim=True)
    assert float(((grad - want).abs() / scale).max()) < 1e-5
    assert float(want.abs().amax()) > 0


@pytest.mark.parametrize("discrete", [False, True], ids=["gaussian", "categorical"])
def test_fused_update_follows_the_autograd_update(discrete, monkeypatch):
    """Four epochs of minibatches through each path: the same losses and parameters, to rounding."""
    K = 2
    a = _learner(discrete, K)
    b = copy.deepcopy(a)
    b.adam.param = b.net.flat  # the deep copy's optimizer must step the copy's leaf
    part = _part(a, K, 256, discrete)
    settings = _settings(0.2, 0.01, epochs=4)

    def run(learner, analytic):
        learner.fast = analytic
        gens = [torch.Generator().manual_seed(k) for k in range(K)]
        return update_members(part, learner, objective=ClipObjective(), coef=torch.tensor([0.2, 0.1]),
                              settings=settings, permutations=[lambda n, g=g: torch.randperm(n, generator=g)
                                                               for g in gens])

    fused, plain = run(a, True), run(b, False)
    for f, p in zip(fused, plain):
        assert f.nonfinite is None and p.nonfinite is None
        for key in f.stats:
            assert f.stats[key] == pytest.approx(p.stats[key], rel=1e-4, abs=1e-6), key
    torch.testing.assert_close(a.net.flat, b.net.flat, rtol=1e-5, atol=1e-6)
    assert not torch.equal(a.net.flat, _learner(discrete, K).net.flat), "the update must have moved the weights"


class HalfClip(ClipObjective):
    """A user's objective: the clipped surrogate at half weight. The fast update does not know
    its gradient, so the engine must take autograd through its reference loss."""

    def member_loss(self, new_logp, old_logp, adv, coef, mask, coef_high=None):
        loss, clip_frac, approx_kl = super().member_loss(new_logp, old_logp, adv, coef, mask, coef_high)
        return 0.5 * loss, clip_frac, approx_kl


def test_an_objective_the_fast_update_does_not_cover_takes_autograd(monkeypatch):
    from ppobr import fast

    assert fast.covers(ClipObjective()) and not fast.covers(HalfClip())
    a = _learner(False, 1)
    part = _part(a, 1, 128, False)
    calls = []
    monkeypatch.setattr(type(a), "loss_and_grad", lambda *args: calls.append(1) or None)
    before = a.net.flat.detach().clone()
    (res,) = update_members(part, a, objective=HalfClip(), coef=torch.tensor([0.2]),
                            settings=_settings(0.2, 0.0), permutations=[torch.randperm])
    assert not calls, "the fast path ran for an objective it does not cover"
    assert res.nonfinite is None and res.stats["policy_loss"] is not None
    assert not torch.equal(before, a.net.flat.detach())


@pytest.mark.parametrize("discrete", [False, True], ids=["gaussian", "categorical"])
def test_the_reference_network_is_the_members_own_network(discrete):
    """StackedActorCritic.evaluate (the reference MLP forward and distributions of
    ppobr.functional) gives each member what its own nn.Module gives, and the numpy rollout
    policy samples with the same log-probs, values and entropies."""
    import numpy as np

    from ppobr.ppo.networks import NumpyStackedPolicy

    K = 2
    learner = _learner(discrete, K)
    part = _part(learner, K, 32, discrete)
    logp, ent, value = learner.net.evaluate(part["obs"], part["act"])
    for k, net in enumerate(learner.net.nets):
        want = net.evaluate(part["obs"][k], part["act"][k])
        for got, exp in zip((logp[k], ent[k], value[k]), want):
            torch.testing.assert_close(got, exp, rtol=1e-5, atol=1e-5)
    policy = NumpyStackedPolicy(learner.net.nets)
    outs = policy.step(part["obs"].numpy().astype(np.float64), [np.random.default_rng(k) for k in range(K)])
    for k, (actions, lp, v, e) in enumerate(outs):
        act = torch.as_tensor(actions, dtype=torch.int64 if discrete else torch.float32)
        ref_logp, ref_ent, ref_value = learner.net.nets[k].evaluate(part["obs"][k], act)
        np.testing.assert_allclose(lp, ref_logp.detach().numpy(), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(v, ref_value.detach().numpy(), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(e, ref_ent.detach().numpy(), rtol=1e-4, atol=1e-4)


def test_a_network_the_stacked_path_does_not_cover_trains_through_its_own_modules(monkeypatch):
    """Change the network (ReLU in place of tanh) and nothing else: the run leaves the stacked
    learner, its fast update and the numpy rollout policy, and trains through the modules."""
    from torch import nn

    from ppobr.learners import EagerLearner
    from ppobr.ppo import PPOConfig, PPOTrainer
    from ppobr.ppo import trainer as trainer_module
    from ppobr.ppo.networks import MLPActorCritic, build_actor_critic, stackable

    def relu_net(obs_space, action_space, *, hidden):
        net = build_actor_critic(obs_space, action_space, hidden=hidden)
        for seq in (net.actor, net.critic):
            for i, m in enumerate(seq):
                if isinstance(m, nn.Tanh):
                    seq[i] = nn.ReLU()
        return net

    monkeypatch.setattr(trainer_module, "build_actor_critic", relu_net)
    tr = PPOTrainer(PPOConfig(env="Pendulum-v1", total_timesteps=2 * 512, num_steps=512, num_minibatches=8,
                              progress=False, tensorboard=False))
    try:
        assert isinstance(tr.net, MLPActorCritic) and not stackable(tr.net)
        assert isinstance(tr.learner, EagerLearner)
        before = [p.detach().clone() for p in tr.net.parameters()]
        rows = tr.train()
    finally:
        tr.close()
    assert len(rows) == 2 and all(math.isfinite(r["policy_loss"]) for r in rows)
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, tr.net.parameters()))
