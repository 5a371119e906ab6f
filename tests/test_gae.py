"""GAE against hand-computed values, with termination and truncation apart."""

import numpy as np
import pytest
import torch

from ppobr.gae import compute_gae


def test_single_env_hand_computed():
    # 3 steps; step 1 terminates (next value ignored), step 2 is mid-episode.
    r = np.array([1.0, 2.0, 3.0])
    v = np.array([0.5, 1.0, 1.5])
    nv = np.array([1.0, 9.0, 2.0])
    term = np.array([False, True, False])
    trunc = np.zeros(3, bool)
    g, lam = 0.9, 0.8
    d2 = 3.0 + 0.9 * 2.0 - 1.5
    d1 = 2.0 - 1.0
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    a2 = d2
    a1 = d1  # recursion stops at the termination
    a0 = d0 + g * lam * a1
    adv, ret = compute_gae(r, v, nv, term, trunc, g, lam)
    np.testing.assert_allclose(adv, [a0, a1, a2])
    np.testing.assert_allclose(ret, adv + v)


def test_truncation_bootstraps_but_stops_recursion():
    r = np.array([1.0, 1.0])
    v = np.array([0.0, 0.0])
    nv = np.array([5.0, 7.0])  # nv[0] = V(final obs of the truncated episode)
    adv, _ = compute_gae(r, v, nv, np.zeros(2, bool), np.array([True, False]), 0.5, 1.0)
    # truncated step keeps gamma * V(final_obs) but does not add A_1
    np.testing.assert_allclose(adv, [1.0 + 0.5 * 5.0, 1.0 + 0.5 * 7.0])
    adv_t, _ = compute_gae(r, v, nv, np.array([True, False]), np.zeros(2, bool), 0.5, 1.0)
    np.testing.assert_allclose(adv_t, [1.0, 1.0 + 0.5 * 7.0])


def test_lambda_one_is_discounted_return_minus_value():
    rng = np.random.default_rng(0)
    r = rng.normal(size=6)
    v = rng.normal(size=6)
    nv = np.append(v[1:], 0.3)
    adv, ret = compute_gae(r, v, nv, np.zeros(6, bool), np.zeros(6, bool), 0.9, 1.0)
    mc = [sum(0.9 ** (k - t) * r[k] for k in range(t, 6)) + 0.9 ** (6 - t) * 0.3 for t in range(6)]
    np.testing.assert_allclose(ret, mc)


def test_torch_matches_numpy_multi_env():
    rng = np.random.default_rng(1)
    shape = (7, 3)
    r, v, nv = (rng.normal(size=shape) for _ in range(3))
    term = rng.random(shape) < 0.2
    trunc = (rng.random(shape) < 0.2) & ~term
    a_np, r_np = compute_gae(r, v, nv, term, trunc)
    a_t, r_t = compute_gae(*(torch.tensor(x) for x in (r, v, nv, term, trunc)))
    np.testing.assert_allclose(a_t.numpy(), a_np)
    np.testing.assert_allclose(r_t.numpy(), r_np)


def test_shape_mismatch_and_bad_params():
    z = np.zeros(3)
    with pytest.raises(ValueError, match="one shape"):
        compute_gae(z, z, np.zeros(4), z, z)
    with pytest.raises(ValueError, match="gamma"):
        compute_gae(z, z, z, z, z, gamma=1.5)
