"""The losses, with hand-computed numbers."""

import math

import pytest
import torch

from ppobr.losses import AdaptiveKLPenalty, clipped_surrogate, kl_penalty_surrogate, value_loss


def logs(ratios):
    return torch.log(torch.tensor(ratios, dtype=torch.float64)), torch.zeros(len(ratios), dtype=torch.float64)


def test_scalar_epsilon_hand_computed():
    new, old = logs([0.5, 1.0, 1.5, 1.1])
    adv = torch.tensor([1.0, -1.0, 2.0, -3.0], dtype=torch.float64)
    out = clipped_surrogate(new, old, adv, 0.2)
    # min(r A, clip(r) A): 0.5*1=0.5 vs 0.8 -> 0.5 ; -1 ; 3 vs 2.4 -> 2.4 ; -3.3 vs -3.3
    assert float(out.loss) == pytest.approx(-(0.5 - 1.0 + 2.4 - 3.3) / 4)
    assert float(out.clip_fraction) == pytest.approx(0.5)
    kl = [(r - 1) - math.log(r) for r in (0.5, 1.0, 1.5, 1.1)]
    assert float(out.approx_kl) == pytest.approx(sum(kl) / 4)
    assert float(out.ratio_max) == pytest.approx(1.5) and float(out.ratio_min) == pytest.approx(0.5)


def test_per_sample_epsilon_and_mask():
    new, old = logs([1.5, 1.5, 1.5])
    adv = torch.ones(3, dtype=torch.float64)
    eps = torch.tensor([0.1, 0.3, 0.6], dtype=torch.float64)
    out = clipped_surrogate(new, old, adv, eps)
    assert float(out.loss) == pytest.approx(-(1.1 + 1.3 + 1.5) / 3)
    out_m = clipped_surrogate(new, old, adv, eps, mask=torch.tensor([True, False, True]))
    assert float(out_m.loss) == pytest.approx(-(1.1 + 1.5) / 2)
    assert float(out_m.clip_fraction) == pytest.approx(0.5)


def test_per_token_equal_to_scalar_when_all_equal():
    torch.manual_seed(0)
    new, old = torch.randn(4, 9, dtype=torch.float64), torch.randn(4, 9, dtype=torch.float64)
    adv = torch.randn(4, 1, dtype=torch.float64).expand(4, 9)
    mask = torch.rand(4, 9) > 0.3
    a = clipped_surrogate(new, old, adv, 0.2, mask=mask)
    b = clipped_surrogate(new, old, adv, torch.full((4, 9), 0.2, dtype=torch.float64), mask=mask)
    assert torch.allclose(a.loss, b.loss) and torch.allclose(a.clip_fraction, b.clip_fraction)


def test_asymmetric_epsilon():
    new, old = logs([0.7, 1.25])
    adv = torch.tensor([-1.0, 1.0], dtype=torch.float64)
    out = clipped_surrogate(new, old, adv, 0.2, epsilon_high=0.28)
    # r=0.7, A<0: min(-0.7, -0.8) = -0.8 ; r=1.25 inside the high clip -> 1.25
    assert float(out.loss) == pytest.approx(-(-0.8 + 1.25) / 2)
    assert float(out.clip_fraction) == pytest.approx(0.5)


def test_gradient_is_zero_where_clipped():
    new = torch.log(torch.tensor([1.5, 1.05], dtype=torch.float64)).requires_grad_()
    out = clipped_surrogate(new, torch.zeros(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64), 0.2)
    out.loss.backward()
    assert new.grad[0] == 0 and new.grad[1] != 0


def test_bad_epsilon():
    new, old = logs([1.0])
    with pytest.raises(ValueError, match="epsilon"):
        clipped_surrogate(new, old, torch.ones(1, dtype=torch.float64), float("nan"))


def test_value_loss_plain_and_clipped():
    v = torch.tensor([1.0, 3.0])
    ret = torch.tensor([2.0, 0.0])
    old = torch.tensor([1.5, 1.0])
    assert float(value_loss(v, ret)) == pytest.approx(0.5 * (1 + 9) / 2)
    # clipped around old with 0.2: [1.3, 1.2]; errors (0.7^2, 1.2^2) vs (1, 9) -> max
    assert float(value_loss(v, ret, old, clip=0.2)) == pytest.approx(0.5 * (1 + 9) / 2)
    v2 = torch.tensor([2.0, 0.0])  # perfect, but far from old: clipped error dominates
    assert float(value_loss(v2, ret, old, clip=0.2)) == pytest.approx(0.5 * (0.3**2 + 0.8**2) / 2)
    with pytest.raises(ValueError, match="old_values"):
        value_loss(v, ret, clip=0.2)


def test_adaptive_kl_rule():
    p = AdaptiveKLPenalty(target_kl=0.01, beta=1.0)
    assert p.update(0.02) == 2.0
    assert p.update(0.012) == 2.0
    assert p.update(0.005) == 1.0
    p2 = AdaptiveKLPenalty()
    p2.load_state_dict(p.state_dict())
    assert p2.beta == 1.0
    new, old = logs([2.0])
    out = kl_penalty_surrogate(new, old, torch.ones(1, dtype=torch.float64), beta=0.5)
    assert float(out.loss) == pytest.approx(-(2.0 - 0.5 * (1.0 - math.log(2))))
    with pytest.raises(ValueError, match="target_kl"):
        AdaptiveKLPenalty(target_kl=0)
