"""Exact numbers for PPO-BR (Eq. 6), both contraction modes, bounds, baselines, registry."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ppobr.schedules import (
    SCHEDULES,
    ConstantSchedule,
    EntropyOnlySchedule,
    LinearAnnealSchedule,
    NonFiniteSignalError,
    PPOBRSchedule,
    RewardOnlySchedule,
    TrainingSignals,
    as_schedule,
    make_schedule,
    parse_schedule,
    ppobr_threshold,
    schedule_from_state,
)

LOG2 = math.log(2)


def sig(i=0, h=0.5, hmax=LOG2, rets=(), dims=1):
    return TrainingSignals(iteration=i, progress=i / 100, entropy=h, max_entropy=hmax,
                           action_dims=dims, episode_returns=tuple(rets))


@pytest.mark.smoke
def test_import_without_torch():
    code = "import sys; sys.modules['torch'] = None; import ppobr.schedules, ppobr; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_eq6_before_history_is_entropy_only():
    s = PPOBRSchedule(window=3)
    h = 0.5 * math.log(2)  # phi = 0.5
    for i, r in enumerate([10.0, 10.0, 10.0, 10.0, 10.0]):  # 5 < 2 * window points
        eps = s.update(sig(i=i, h=h, rets=[r]))
        assert eps == pytest.approx(0.2 * (1 + 0.5 * math.tanh(0.5)))
        assert s.rho == 0.0
    s.update(sig(i=5, h=h, rets=[10.0]))
    assert s.rho == 1.0  # six flat points: a plateau


def _feed(s, returns, h):
    for i, r in enumerate(returns):
        eps = s.update(sig(i=i, h=h, rets=[r]))
    return eps


@pytest.mark.parametrize("mode", ["plateau", "progress"])
def test_eq6_hand_computed_with_history(mode):
    # window 2: history [0, 10, 20, 30]; smoothed R: mean(20, 30) - mean(0, 10) = 20;
    # range 30; x = 2/3; psi = 1 - exp(-(2/3) / 0.5)
    s = PPOBRSchedule(window=2, temperature=0.5, contraction=mode)
    h = 0.25 * math.log(2)  # phi = 0.25
    eps = _feed(s, [0.0, 10.0, 20.0, 30.0], h)
    psi = 1 - math.exp(-(2 / 3) / 0.5)
    rho = psi if mode == "progress" else 1 - psi
    expected = 0.2 * (1 + 0.5 * math.tanh(0.25) - 0.3 * math.tanh(rho))
    assert s.rho == pytest.approx(rho)
    assert eps == pytest.approx(expected)


def test_modes_disagree_at_plateau_and_during_progress():
    flat = [5.0] * 4 + [20.0] * 8  # rise, then a long plateau
    plateau, progress = PPOBRSchedule(window=3), PPOBRSchedule(window=3, contraction="progress")
    _feed(plateau, flat, 0.1)
    _feed(progress, flat, 0.1)
    # Last 2 x 3 iterations flat: plateau contracts fully, progress not at all.
    assert plateau.rho == pytest.approx(1.0)
    assert progress.rho == pytest.approx(0.0)
    assert plateau.value < progress.value
    rising = [10.0 * i for i in range(8)]
    plateau, progress = PPOBRSchedule(window=3), PPOBRSchedule(window=3, contraction="progress")
    _feed(plateau, rising, 0.1)
    _feed(progress, rising, 0.1)
    assert plateau.value > progress.value


def test_iterations_without_finished_episodes_add_no_reward_evidence():
    s = PPOBRSchedule(window=2)
    s.update(sig(rets=[1.0]))
    s.update(sig(rets=[]))
    s.update(sig(rets=[]))
    assert list(s.rewards.history) == [1.0]
    s2 = PPOBRSchedule(window=2)
    s2.update(sig(rets=[]))
    assert list(s2.rewards.history) == []


def test_one_episode_then_thirty_iterations_without_one_do_not_contract():
    # episodes that outlast a rollout (Atari, long MuJoCo episodes): silence is not a plateau
    s = PPOBRSchedule()  # window 10, plateau mode
    s.update(sig(h=0.3, rets=[50.0]))
    start = s.value
    for _ in range(30):
        s.update(sig(h=0.3, rets=[]))
        assert s.rho == 0.0
    assert s.value == start == pytest.approx(0.2 * (1 + 0.5 * math.tanh(0.3 / math.log(2))))


def test_a_bad_signal_leaves_the_schedule_unchanged():
    s = PPOBRSchedule()
    before = json.dumps(s.state_dict())
    with pytest.raises(NonFiniteSignalError, match="episode_return"):
        s.update(TrainingSignals(iteration=0, progress=0.0, entropy=1.5, max_entropy=None,
                                 action_dims=3, episode_returns=(1.0, float("nan"))))
    assert json.dumps(s.state_dict()) == before and s.reference_entropy is None
    s.update(TrainingSignals(iteration=0, progress=0.0, entropy=1.5, max_entropy=None, action_dims=3))
    assert s.reference_entropy == 1.5


def test_continuous_entropy_uses_reference_per_dimension():
    s = PPOBRSchedule()
    s.update(sig(h=3.0, hmax=None, dims=2))
    assert s.reference_entropy == 3.0 and s.phi == 1.0
    s.update(sig(h=1.0, hmax=None, dims=2))
    assert s.phi == pytest.approx(math.exp(-1.0))  # (1 - 3) / 2
    s.update(sig(h=5.0, hmax=None, dims=2))
    assert s.phi == 1.0


def test_default_bounds_are_lemma1():
    s = PPOBRSchedule(eps0=0.1, lambda1=0.7, lambda2=0.3)
    assert s.eps_min == pytest.approx(0.07) and s.eps_max == pytest.approx(0.17)


def test_explicit_bounds_clip():
    s = PPOBRSchedule(eps_min=0.19, eps_max=0.21)
    assert s.update(sig(h=math.log(2))) == pytest.approx(0.21)


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=200, deadline=None)
@given(
    entropies=st.lists(st.one_of(finite, st.just(0.0)), min_size=1, max_size=30),
    returns=st.lists(st.lists(st.one_of(finite, st.just(0.0), st.just(-1e300), st.just(1e300)),
                              max_size=3), min_size=1, max_size=30),
    hmax=st.one_of(st.none(), st.floats(0, 1e6)),
    mode=st.sampled_from(["plateau", "progress"]),
    l1=st.floats(0, 5), l2=st.floats(0, 0.99), window=st.integers(1, 12),
)
def test_threshold_always_inside_bounds(entropies, returns, hmax, mode, l1, l2, window):
    s = PPOBRSchedule(lambda1=l1, lambda2=l2, window=window, contraction=mode)
    for i, (h, rets) in enumerate(zip(entropies, returns * 30)):
        try:
            eps = s.update(sig(i=i, h=h, hmax=hmax, rets=rets))
        except NonFiniteSignalError:
            # The mean of huge returns can overflow to inf; that must be refused, not clipped.
            continue
        assert math.isfinite(eps)
        assert s.eps_min - 1e-12 <= eps <= s.eps_max + 1e-12


@settings(max_examples=100, deadline=None)
@given(h=st.lists(finite, min_size=1, max_size=50), hmax=st.one_of(st.none(), st.floats(1e-3, 20)))
def test_elementwise_inside_bounds_numpy_and_torch(h, hmax):
    import torch

    s = PPOBRSchedule()
    s.update(sig(h=0.3, hmax=hmax))
    arr = np.asarray(h)
    out_np = s.elementwise(arr, max_entropy=hmax)
    out_t = s.elementwise(torch.tensor(h, dtype=torch.float64), max_entropy=hmax)
    assert out_np.shape == arr.shape and tuple(out_t.shape) == arr.shape
    assert np.all(out_np >= s.eps_min - 1e-12) and np.all(out_np <= s.eps_max + 1e-12)
    np.testing.assert_allclose(out_t.numpy(), out_np, rtol=1e-12)


def test_elementwise_matches_scalar_formula():
    s = PPOBRSchedule(window=1)
    s.update(sig(h=0.2, rets=[1.0]))
    s.update(sig(h=0.2, rets=[1.0]))  # plateau: rho = 1
    ent = np.array([0.0, 0.3, math.log(2)])
    out = s.elementwise(ent, max_entropy=math.log(2))
    for e, o in zip(ent, out):
        assert o == pytest.approx(ppobr_threshold(e / math.log(2), s.rho, **s._formula()))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_signals_name_the_signal(bad):
    s = PPOBRSchedule()
    with pytest.raises(NonFiniteSignalError, match="entropy"):
        s.update(sig(h=bad))
    with pytest.raises(NonFiniteSignalError, match="episode_return"):
        s.update(sig(rets=[1.0, bad]))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"eps0": 0.0}, "eps0"),
        ({"eps0": -0.1}, "eps0"),
        ({"lambda1": -0.5}, "lambda1"),
        ({"lambda2": -0.1}, "lambda2"),
        ({"lambda2": 1.0}, "lambda2"),
        ({"window": 0}, "window"),
        ({"window": 2.5}, "window"),
        ({"eps_min": 0.3, "eps_max": 0.2}, "eps_max"),
        ({"eps_min": 0.0}, "eps_min"),
        ({"contraction": "sometimes"}, "contraction"),
        ({"temperature": 0.0}, "temperature"),
    ],
)
def test_invalid_hyperparameters_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PPOBRSchedule(**kwargs)


def test_baselines():
    c = ConstantSchedule(0.1)
    assert c.update(sig()) == 0.1 and c.value == 0.1
    a = LinearAnnealSchedule(0.2, 0.05)
    assert a.update(TrainingSignals(0, 0.0, 0.1)) == pytest.approx(0.2)
    assert a.update(TrainingSignals(5, 0.5, 0.1)) == pytest.approx(0.125)
    assert a.update(TrainingSignals(9, 1.0, 0.1)) == pytest.approx(0.05)
    e = EntropyOnlySchedule()
    assert e.lambda2 == 0.0
    _feed(e, [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], 0.0)
    assert e.value == pytest.approx(0.2)  # zero entropy, no reward term
    r = RewardOnlySchedule(window=1)
    _feed(r, [3.0, 3.0], math.log(2))
    assert r.value == pytest.approx(0.2 * (1 - 0.3 * math.tanh(1.0)))
    with pytest.raises(ValueError, match="lambda2"):
        EntropyOnlySchedule(lambda2=0.3)
    with pytest.raises(ValueError, match="eps_end"):
        LinearAnnealSchedule(0.2, 0.3)
    with pytest.raises(ValueError, match="epsilon"):
        ConstantSchedule(0.0)


def test_registry_and_parse():
    assert set(SCHEDULES) == {"ppobr", "constant", "entropy", "reward", "anneal", "kl-target", "clip-higher",
                              "token-prob"}
    s = parse_schedule("ppobr:lambda1=0.7,contraction=progress,window=5")
    assert isinstance(s, PPOBRSchedule)
    assert (s.lambda1, s.contraction, s.window) == (0.7, "progress", 5)
    assert parse_schedule("constant", eps0=0.1).value == 0.1
    assert parse_schedule("0.15").value == 0.15
    assert parse_schedule("ppobr", eps0=0.1).eps0 == 0.1
    with pytest.raises(ValueError, match="unknown schedule 'ppo-br'"):
        parse_schedule("ppo-br")
    with pytest.raises(ValueError, match="key=value"):
        parse_schedule("ppobr:lambda1")
    with pytest.raises(ValueError, match="bad parameters"):
        make_schedule("ppobr", lambda3=1.0)
    assert isinstance(as_schedule(0.2), ConstantSchedule)
    with pytest.raises(TypeError, match="EpsilonSchedule"):
        as_schedule([0.2])  # type: ignore[arg-type]


@pytest.mark.parametrize("name", sorted(SCHEDULES))
def test_state_json_round_trip(name):
    s = make_schedule(name)
    rng = np.random.default_rng(0)
    for i in range(15):
        s.update(TrainingSignals(i, i / 15, float(rng.uniform(0, 0.69)), math.log(2),
                                 episode_returns=tuple(rng.normal(50, 10, size=2))))
    state = json.loads(json.dumps(s.state_dict()))
    restored = schedule_from_state(state)
    assert restored.state_dict() == s.state_dict()
    nxt = TrainingSignals(15, 1.0, 0.2, math.log(2), episode_returns=(70.0,))
    assert restored.update(nxt) == s.update(nxt)


def test_load_state_rejects_other_type_or_params():
    with pytest.raises(ValueError, match="'constant'"):
        PPOBRSchedule().load_state_dict(ConstantSchedule().state_dict())
    with pytest.raises(ValueError, match="params"):
        PPOBRSchedule(lambda1=0.7).load_state_dict(PPOBRSchedule().state_dict())


# ---- the schedule contract -------------------------------------------------------------
def test_a_new_schedule_is_a_subclass_plus_a_registry_entry(monkeypatch):
    from ppobr import schedules

    class Halving(schedules.Schedule):
        """Halves eps0 once training is half done (an example user schedule)."""

        name = "halving"

        def __init__(self, eps0: float = 0.2) -> None:
            super().__init__()
            self.eps0 = float(eps0)
            self._value = self.eps0

        def params(self):
            return {"eps0": self.eps0}

        def update(self, signals):
            self._value = self.eps0 * (0.5 if signals.progress >= 0.5 else 1.0)
            return self._value

    monkeypatch.setitem(schedules.SCHEDULES, "halving", Halving)
    s = schedules.parse_schedule("halving", eps0=0.3)  # what a trainer does with --schedule halving
    assert isinstance(s, schedules.EpsilonSchedule) and isinstance(s, schedules.ElementwiseSchedule)
    assert schedules.checked_update(s, sig()) == 0.3
    assert schedules.checked_update(s, TrainingSignals(iteration=5, progress=0.6, entropy=0.1)) == 0.15
    assert s.diagnostics() == {} and np.all(s.elementwise(np.ones(3)) == 0.15)
    clone = schedules.schedule_from_state(json.loads(json.dumps(s.state_dict())))
    assert clone.value == 0.15 and clone.params() == {"eps0": 0.3}


@pytest.mark.parametrize("bad", [float("nan"), 0.0, -0.1, float("inf"), "wide"])
def test_checked_update_refuses_an_unusable_threshold(bad):
    from ppobr.schedules import ScheduleError, checked_update

    class Broken:
        value = 0.2

        def update(self, signals):
            return bad

        def state_dict(self):
            return {}

        def load_state_dict(self, state):
            pass

    with pytest.raises(ScheduleError, match="Broken.update returned"):
        checked_update(Broken(), sig())


def test_spec_is_parsed_once_and_kl_is_the_objective_shortcut():
    from ppobr.schedules import ScheduleSpec

    spec = ScheduleSpec.parse("PPOBR:lambda1=0.7,contraction=progress")
    assert spec == ScheduleSpec("ppobr", {"lambda1": 0.7, "contraction": "progress"})
    assert ScheduleSpec.parse("0.25") == ScheduleSpec("constant", {"epsilon": 0.25})
    assert ScheduleSpec.parse("kl").is_kl_shortcut
    with pytest.raises(ValueError, match="KL-PPO objective"):
        ScheduleSpec.parse("kl").build(eps0=0.2)
    # the spec's own parameters win over a trainer's defaults; eps0 reaches every schedule
    s = ScheduleSpec.parse("ppobr:lambda1=0.6").build(eps0=0.1, lambda1=0.7)
    assert (s.eps0, s.lambda1) == (0.1, 0.6)
    assert ScheduleSpec.parse("constant").build(eps0=0.15).value == 0.15


def test_phi_is_one_formula_for_floats_arrays_and_tensors():
    import torch

    from ppobr.signals import normalized_entropy

    hs = [0.0, 0.3, 0.69, 2.0]
    for kw in (dict(max_entropy=math.log(2), reference_entropy=None),
               dict(max_entropy=None, reference_entropy=0.5, action_dims=2),
               dict(max_entropy=None, reference_entropy=None)):
        scalars = [normalized_entropy(h, **kw) for h in hs]
        assert all(isinstance(x, float) for x in scalars)
        assert np.allclose(normalized_entropy(np.array(hs), **kw), scalars)
        assert np.allclose(normalized_entropy(torch.tensor(hs, dtype=torch.float64), **kw).numpy(), scalars)


def test_every_python_entry_takes_a_schedule_spec_string():
    """rl-zoo3's YAML carries strings: PPOBRCallback("ppobr") must work as --schedule ppobr does."""
    from ppobr.schedules import PPOBRSchedule, as_schedule

    s = as_schedule("ppobr:lambda1=0.7")
    assert isinstance(s, PPOBRSchedule) and s.lambda1 == 0.7
    assert as_schedule("0.25").value == 0.25
    with pytest.raises(ValueError, match="unknown schedule 'nope'"):
        as_schedule("nope")
    pytest.importorskip("stable_baselines3")
    from ppobr_sb3 import PPOBRCallback

    assert isinstance(PPOBRCallback("ppobr").schedule, PPOBRSchedule)
