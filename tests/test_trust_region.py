"""The trust-region rules beyond PPO-BR: kl-target, clip-higher and dual-clip, under the same
protocol, in both trainers (and the SB3 callback where they apply), with exact resume."""

from __future__ import annotations

import math

import pytest
import torch

from ppobr import ClipHigherSchedule, KLTargetSchedule, TrainingSignals, parse_schedule
from ppobr.functional import dual_clipped_objective
from ppobr.losses import clipped_surrogate
from ppobr.marl import MARLConfig, MARLTrainer
from ppobr.marl.trainer import TIMING_KEYS
from ppobr.objectives import ClipObjective, DualClipObjective, make_objective
from ppobr.ppo import PPOConfig, PPOTrainer
from ppobr.schedules import ScheduleError, schedule_from_state, thresholds

QUIET = dict(progress=False, tensorboard=False)


def sig(kl):
    return TrainingSignals(iteration=0, progress=0.0, entropy=0.5, approx_kl=kl)


# ---------------------------------------------------------------------------- kl-target
def test_kl_target_steps_epsilon_by_the_last_kl_within_its_bounds():
    s = parse_schedule("kl-target", eps0=0.2)
    assert isinstance(s, KLTargetSchedule) and s.params()["target"] == 0.01
    assert s.update(sig(None)) == 0.2                          # no update yet: held
    assert s.update(sig(0.001)) == pytest.approx(0.3)          # KL < target / 2: widen x1.5
    assert s.update(sig(0.012)) == pytest.approx(0.3)          # inside [target / 2, 2 target]: held
    assert s.update(sig(0.05)) == pytest.approx(0.2)           # KL > 2 target: narrow / 1.5
    for _ in range(10):
        s.update(sig(1.0))
    assert s.value == 0.05                                     # the lower bound
    for _ in range(10):
        s.update(sig(1e-6))
    assert s.value == 0.5                                      # the upper bound
    assert s.diagnostics() == {"kl": 1e-6, "move": 1.0}
    back = schedule_from_state(s.state_dict())
    assert back.value == s.value and back.diagnostics() == s.diagnostics()
    assert back.update(sig(0.05)) == s.update(sig(0.05))


def test_kl_target_refuses_bad_parameters_and_signals():
    with pytest.raises(ValueError, match="factor"):
        KLTargetSchedule(factor=1.0)
    with pytest.raises(ValueError, match="eps_min"):
        KLTargetSchedule(eps0=0.2, eps_min=0.3)
    s = KLTargetSchedule()
    with pytest.raises(ValueError, match="approx_kl"):
        s.update(sig(float("nan")))
    assert s.value == 0.2


def test_kl_target_in_training_follows_the_previous_iterations_kl(tmp_path):
    cfg = PPOConfig(env="CartPole-v1", schedule="kl-target:target=0.002", total_timesteps=6 * 512,
                    run_dir=str(tmp_path / "r"), **QUIET)
    tr = PPOTrainer(cfg)
    rows = tr.train()
    tr.close()
    eps = [r["epsilon"] for r in rows]
    assert eps[0] == 0.2 and len(set(eps)) > 1, eps                    # the rule acts
    for prev, row in zip(rows, rows[1:]):
        kl, e0 = prev["approx_kl"], prev["epsilon"]
        want = e0 / 1.5 if kl > 0.004 else e0 * 1.5 if kl < 0.001 else e0
        assert row["epsilon"] == pytest.approx(min(0.5, max(0.05, want)))
        assert row["epsilon_kl"] == pytest.approx(kl)


# ---------------------------------------------------------------------------- clip-higher
def test_clip_higher_carries_an_upper_threshold_and_old_schedules_stay_symmetric():
    s = parse_schedule("clip-higher", eps0=0.2)
    assert isinstance(s, ClipHigherSchedule) and thresholds(s) == (0.2, 0.28)
    ent = torch.rand(3, 4)
    assert torch.all(s.elementwise(ent) == 0.2) and torch.allclose(s.elementwise_high(ent), torch.full((3, 4), 0.28))
    for name in ("ppobr", "constant", "entropy", "reward", "anneal", "kl-target"):
        assert thresholds(parse_schedule(name, eps0=0.2))[1] is None, name

    class Bad(ClipHigherSchedule):
        @property
        def value_high(self):
            return float("nan")

    from ppobr.schedules import checked_update

    with pytest.raises(ScheduleError, match="value_high"):
        checked_update(Bad(), sig(None))


def test_the_asymmetric_bound_reaches_the_loss():
    torch.manual_seed(0)
    new, old, adv = torch.randn(1, 256) * 0.3, torch.zeros(1, 256), torch.randn(1, 256)
    coef, high = torch.tensor([[0.2]]), torch.tensor([[0.28]])
    sym = ClipObjective().member_loss(new, old, adv, coef, None)
    asym = ClipObjective().member_loss(new, old, adv, coef, None, high)
    ref = clipped_surrogate(new, old, adv, 0.2, epsilon_high=0.28)
    assert float(asym[0]) == pytest.approx(float(ref.loss))
    assert float(asym[1]) == pytest.approx(float(ref.clip_fraction))
    assert float(asym[0]) != pytest.approx(float(sym[0])) and float(asym[1]) < float(sym[1])


def test_clip_higher_in_both_trainers_logs_both_thresholds(tmp_path):
    tr = PPOTrainer(PPOConfig(env="CartPole-v1", schedule="clip-higher", total_timesteps=2 * 512, **QUIET))
    rows = tr.train()
    tr.close()
    assert rows[-1]["epsilon"] == 0.2 and rows[-1]["epsilon_high"] == pytest.approx(0.28)
    m = MARLTrainer(MARLConfig(env="mpe2.simple_spread", schedule="clip-higher:eps_high=0.3", per_agent=True,
                               total_timesteps=128, num_envs=2, num_steps=32, num_minibatches=2, update_epochs=1,
                               **QUIET))
    rows = m.train()
    m.close()
    assert rows[-1]["epsilon_high"] == pytest.approx(0.3)
    assert all(rows[-1][f"epsilon_high/{a}"] == pytest.approx(0.3) for a in m.spec.agents)
    assert "epsilon_high" not in PPOTrainer(PPOConfig(env="CartPole-v1", total_timesteps=512, **QUIET)).train()[0]


# ---------------------------------------------------------------------------- dual-clip
def test_dual_clip_bounds_negative_advantages_by_c_times_a():
    ratio = torch.tensor([3.0, 3.0, 0.5, 1.0])
    adv = torch.tensor([-1.0, 1.0, -1.0, -2.0])
    # PPO's clipped objective: min(rA, clip(r, 0.8, 1.2) A) = -3, 1.2, -0.8, -2
    got, floor = dual_clipped_objective(ratio, adv, 0.8, 1.2, 2.0)
    assert got.tolist() == pytest.approx([-2.0, 1.2, -0.8, -2.0])
    assert floor.tolist() == [True, False, False, False]  # only the first is past c = 2
    with pytest.raises(ValueError, match="c=1.0 is invalid"):
        DualClipObjective(1.0)
    assert isinstance(make_objective("dual-clip"), DualClipObjective)
    assert make_objective("dual-clip:c=2.5").c == 2.5
    with pytest.raises(ValueError, match=r"objective='dual-clip:c=0.5' is invalid: c=0.5 is invalid"):
        PPOConfig(objective="dual-clip:c=0.5")


@pytest.mark.parametrize("spec, error", [
    ("kl:tgt=0.02", "objective 'kl' has no parameter tgt; it takes target"),
    ("clip:c=3", "objective 'clip' has no parameter c; it takes no parameters"),
    ("kl:target=-1", "target=-1 is invalid"),
    ("kl:beta", "bad objective parameter 'beta'"),
    ("trpo", r"unknown objective 'trpo'; choose one of \['clip', 'dual-clip', 'kl'\]"),
])
def test_objective_specs_are_checked_against_the_registry(spec, error):
    with pytest.raises(ValueError, match=error):
        PPOConfig(objective=spec)


def test_objective_specs_record_their_non_default_parameters_and_old_configs_load():
    from ppobr.marl import MARLConfig
    from ppobr.runlog import upgrade_config

    assert PPOConfig(objective="kl:target=0.02").objective == "kl:target=0.02"
    assert PPOConfig(objective="dual-clip:c=3").objective == "dual-clip"  # c = 3 is the default
    assert MARLConfig(env="mpe2.simple_spread_v3", objective="kl:beta=0.5").build_objective().beta == 0.5
    assert make_objective("kl:target=0.02,beta=2").penalty.target_kl == 0.02
    # a config.json written when each objective had fields of its own
    old = {"kind": "ppo", "env": "CartPole-v1", "objective": "kl", "kl_target": 0.02, "kl_beta": 1.0,
           "dual_clip_c": 3.0}
    assert upgrade_config(old)["objective"] == "kl:target=0.02"
    assert "kl_target" not in upgrade_config(old)
    cfg = PPOConfig.from_dict({**old, "objective": "dual-clip", "dual_clip_c": 1.5})
    assert cfg.objective == "dual-clip:c=1.5" and cfg.build_objective().c == 1.5


def test_dual_clip_reports_the_share_of_samples_its_floor_bounds():
    # ratios 4, 4, 2, 0.5 with advantages -1, +1, -1, -1 and c = 3: only the first is past c on
    # a negative advantage, so the floor bounds 1 sample of 4; a mask that drops it: none
    old = torch.zeros(1, 4)
    new = torch.log(torch.tensor([[4.0, 4.0, 2.0, 0.5]]))
    adv = torch.tensor([[-1.0, 1.0, -1.0, -1.0]])
    coef = torch.full((1, 1), 0.2)
    loss, clip_frac, kl, floor = DualClipObjective(3.0).member_loss(new, old, adv, coef, None)
    assert floor.tolist() == pytest.approx([0.25])
    assert clip_frac.tolist() == pytest.approx([1.0])  # every ratio left [0.8, 1.2]
    mask = torch.tensor([[False, True, True, True]])
    assert DualClipObjective(3.0).member_loss(new, old, adv, coef, mask)[3].tolist() == [0.0]
    assert len(ClipObjective().member_loss(new, old, adv, coef, None)) == 3  # PPO has no floor


def test_dual_clip_changes_training_and_composes_with_any_schedule():
    def run(objective, schedule="constant"):
        objective = "dual-clip:c=1.05" if objective == "dual-clip" else objective
        tr = PPOTrainer(PPOConfig(env="CartPole-v1", objective=objective, schedule=schedule,
                                  total_timesteps=3 * 512, update_epochs=8, **QUIET))
        try:
            return tr.train()
        finally:
            tr.close()

    clip, dual = run("clip"), run("dual-clip")
    assert clip[0]["policy_loss"] == pytest.approx(dual[0]["policy_loss"], abs=0.5)  # same neighbourhood
    # with c = 1.05 the floor binds: the metrics say how often, and PPO's carry no such key
    floors = [r["dual_clip_fraction"] for r in dual]
    assert all(0 <= f < 1 for f in floors) and max(floors) > 0 and "dual_clip_fraction" not in clip[0]
    assert [r["policy_loss"] for r in clip] != [r["policy_loss"] for r in dual]     # the rule acts
    assert run("dual-clip", "ppobr")[-1]["epsilon"] is not None
    m = MARLTrainer(MARLConfig(env="mpe2.simple_spread", objective="dual-clip", total_timesteps=128, num_envs=2,
                               num_steps=32, num_minibatches=2, update_epochs=1, **QUIET))
    last = m.train()[-1]
    assert math.isfinite(last["policy_loss"]) and 0 <= last["dual_clip_fraction"] <= 1
    m.close()


# ---------------------------------------------------------------------------- resume
def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


@pytest.mark.parametrize("kind, schedule, objective", [
    ("ppo", "kl-target", "clip"), ("ppo", "clip-higher", "clip"), ("ppo", "constant", "dual-clip"),
    ("marl", "kl-target", "clip"), ("marl", "clip-higher", "dual-clip"),
])
def test_each_rule_resumes_exactly(tmp_path, kind, schedule, objective):
    if kind == "ppo":
        def make(d, resume=False):
            return PPOTrainer(PPOConfig(env="CartPole-v1", schedule=schedule, objective=objective, seed=2,
                                        total_timesteps=4 * 512, checkpoint_every=1, run_dir=str(d), resume=resume,
                                        **QUIET))
    else:
        def make(d, resume=False):
            return MARLTrainer(MARLConfig(env="mpe2.simple_spread", schedule=schedule, objective=objective, seed=2,
                                          per_agent=True, total_timesteps=4 * 64, num_envs=2, num_steps=32,
                                          num_minibatches=2, update_epochs=2, checkpoint_every=1, run_dir=str(d),
                                          resume=resume, **QUIET))
    whole = make(tmp_path / "whole")
    want = whole.train()
    whole.close()
    first = make(tmp_path / "split")
    got = first.train(max_iterations=2)
    first.close()
    second = make(tmp_path / "split", resume=True)
    got += second.train()
    second.close()
    assert _strip(got) == _strip(want)


# ---------------------------------------------------------------------------- SB3
def test_sb3_callback_feeds_kl_target_and_refuses_an_asymmetric_clip():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from ppobr_sb3 import PPOBRCallback

    with pytest.raises(ValueError, match="symmetric"):
        PPOBRCallback(ClipHigherSchedule())
    cb = PPOBRCallback(KLTargetSchedule(target=0.5))
    PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32, n_epochs=2, seed=0, device="cpu").learn(256, callback=cb)
    # the first rollout has no train() behind it; after that SB3's own approx_kl (far below the
    # target) widens epsilon at every step
    assert cb.history[:3] == pytest.approx([0.2, 0.2, 0.3]) and cb.history[-1] == 0.5
    assert 0 < cb.schedule.diagnostics()["kl"] < 0.25


def test_per_agent_kl_target_reads_each_agents_own_kl():
    m = MARLTrainer(MARLConfig(env="ppobr.marl.toy", schedule="kl-target:target=0.001", per_agent=True, seed=1,
                               env_kwargs='{"n_actions": [2, 5], "obs_dims": [3, 7]}', total_timesteps=4 * 64,
                               num_envs=2, num_steps=32, num_minibatches=2, update_epochs=4, **QUIET))
    rows = m.train()
    m.close()
    for prev, row in zip(rows, rows[1:]):
        for a in m.spec.agents:
            assert row[f"epsilon_kl/{a}"] == pytest.approx(prev[f"approx_kl/{a}"])
    assert any(r[f"approx_kl/{m.spec.agents[0]}"] != r[f"approx_kl/{m.spec.agents[1]}"] for r in rows)
