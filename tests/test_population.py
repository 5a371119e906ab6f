"""Populations: many single-agent runs in one process (stacked parameters, batched updates)."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from gymnasium import spaces

from ppobr.learners import StackedLearner
from ppobr.ppo import PPOConfig, PPOPopulation, PPOTrainer
from ppobr.ppo.networks import MLPActorCritic
from ppobr.runlog import read_metrics

QUIET = dict(progress=False, tensorboard=False)
TIME_KEYS = ("time_s", "steps_per_second", "schedule_time_s")


def cfg(tmp_path, name, **kw) -> PPOConfig:
    base = dict(env="CartPole-v1", num_envs=2, num_steps=64, num_minibatches=2, update_epochs=2,
                total_timesteps=64 * 2 * 8, checkpoint_every=2, run_dir=str(tmp_path / name), **QUIET)
    base.update(kw)
    return PPOConfig(**base)


def strip(rows):
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


def same_rows(a, b, rel=None):
    """Every metric but the timings equal: bit for bit, or to ``rel`` relative tolerance."""
    assert len(a) == len(b)
    for i, (x, y) in enumerate(zip(strip(a), strip(b))):
        if rel is None:
            assert x == y, (i, {k: (x.get(k), y.get(k)) for k in set(x) | set(y) if x.get(k) != y.get(k)})
        else:
            assert x.keys() == y.keys(), i
            for k in x:
                want = y[k] if not isinstance(y[k], float) else pytest.approx(y[k], rel=rel, abs=1e-6)
                assert x[k] == want, (i, k, x[k], y[k])


def test_stacked_network_and_adam_match_the_eager_ones():
    for space in (spaces.Discrete(3), spaces.Box(-1, 1, (2,))):
        torch.manual_seed(0)
        nets = [MLPActorCritic(4, space, (8, 8)) for _ in range(3)]
        refs = [copy.deepcopy(n) for n in nets]
        learner = StackedLearner(nets, 1e-2)
        opts = [torch.optim.Adam(r.parameters(), lr=1e-2, eps=1e-5) for r in refs]
        obs = torch.randn(3, 16, 4)
        act = torch.randint(0, 3, (3, 16)) if isinstance(space, spaces.Discrete) else torch.randn(3, 16, 2)
        active = torch.tensor([True, False, True])
        for _ in range(4):
            logp, ent, val = learner.net.evaluate(obs, act)
            learner.zero_grad()
            (logp.mean(1) + ent.mean(1) + val.pow(2).mean(1)).sum().backward()
            learner.clip_and_step(active, 0.5)
            for k, (r, o) in enumerate(zip(refs, opts)):
                lp, e, v = r.evaluate(obs[k], act[k])
                assert torch.allclose(lp, logp[k]) and torch.allclose(v, val[k]) and torch.allclose(e, ent[k])
                if active[k]:
                    o.zero_grad()
                    (lp.mean() + e.mean() + v.pow(2).mean()).backward()
                    torch.nn.utils.clip_grad_norm_(r.parameters(), 0.5)
                    o.step()
        for k, (net, ref) in enumerate(zip(nets, refs)):
            for p, q in zip(net.parameters(), ref.parameters()):
                assert torch.allclose(p, q, atol=1e-6), k
        # an inactive member was never stepped: its Adam state is empty, its weights untouched
        assert learner.optimizers[1].state_dict()["state"] == {}
        sd = learner.optimizers[0].state_dict()
        assert float(sd["state"][0]["step"]) == 4
        assert opts[0].state_dict()["state"][0]["exp_avg"].shape == sd["state"][0]["exp_avg"].shape


@pytest.mark.parametrize("case", [
    dict(schedule="ppobr"),
    dict(schedule="constant", target_kl=0.002),
    dict(schedule="kl"),
    dict(env="Pendulum-v1", schedule="ppobr", num_steps=200, num_minibatches=4, total_timesteps=2000),
])
def test_a_member_matches_the_same_seed_trained_alone(tmp_path, case):
    alone = {}
    for s in (1, 2, 3):
        tr = PPOTrainer(cfg(tmp_path, f"alone{s}", seed=s, **case))
        alone[s] = tr.train()
        tr.close()
    # the members in another order, and a larger population: neither changes a member's bits
    seeds = (3, 1, 2, 3, 2, 1) if "env" not in case else (2, 3, 1)
    pop = PPOPopulation([cfg(tmp_path, f"pop{k}", seed=s, **case) for k, s in enumerate(seeds)])
    rows = pop.train()
    pop.close()
    # Discrete policies match bit for bit on every CPU we have run. The Gaussian policy's
    # batched update rounds differently from the eager one on some CPUs (AVX2-only AMD EPYC:
    # members after the first differ by ~1e-8 relative from the first update on; Intel Xeon:
    # bit for bit), so the continuous case is checked to float rounding.
    rel = 1e-5 if "env" in case else None
    for k, s in enumerate(seeds):
        same_rows(rows[k], alone[s], rel=rel)
    if "target_kl" in case:  # the target_kl stop is per member: they stopped after different epochs
        assert len({r[1]["approx_kl"] for r in rows}) == 3


def test_members_may_differ_in_schedule_and_budget(tmp_path):
    pop = PPOPopulation([cfg(tmp_path, "a", seed=1, schedule="constant"),
                         cfg(tmp_path, "b", seed=1, schedule="ppobr", total_timesteps=64 * 2 * 4)],
                        schedules=[0.1, None])
    rows = pop.train()
    pop.close()
    assert [len(r) for r in rows] == [8, 4]
    assert {r["epsilon"] for r in rows[0]} == {0.1}
    assert len({r["epsilon"] for r in rows[1]}) > 1


def test_population_resumes_exactly(tmp_path):
    whole = PPOPopulation([cfg(tmp_path, f"w{s}", seed=s) for s in (1, 2)])
    want = whole.train()
    whole.close()
    part = PPOPopulation([cfg(tmp_path, f"r{s}", seed=s) for s in (1, 2)])
    part.train(max_iterations=5)  # stops after iteration 5; the checkpoint is written there
    part.close()
    again = PPOPopulation([cfg(tmp_path, f"r{s}", seed=s, resume=True) for s in (1, 2)])
    again.train()
    again.close()
    for s, rows in zip((1, 2), want):
        assert strip(read_metrics(tmp_path / f"r{s}" / "metrics.jsonl")) == strip(rows)


def test_a_members_checkpoint_holds_its_own_weights_only(tmp_path):
    # a member's parameters are views of the population's stacked tensor: its checkpoint must
    # not carry the other members' weights (the size of a run trained alone, not K times it)
    alone = PPOTrainer(cfg(tmp_path, "alone", seed=1, hidden_sizes=(256, 256)))
    alone.train(until_step=alone.cfg.batch_size * 2)
    alone.close()
    pop = PPOPopulation([cfg(tmp_path, f"m{s}", seed=s, hidden_sizes=(256, 256)) for s in range(1, 9)])
    pop.train(max_iterations=2)
    pop.close()
    size = (tmp_path / "alone" / "checkpoints" / "latest.pt").stat().st_size
    for s in range(1, 9):
        assert (tmp_path / f"m{s}" / "checkpoints" / "latest.pt").stat().st_size < 1.2 * size


def test_a_member_that_diverges_stops_and_the_others_go_on(tmp_path):
    pop = PPOPopulation([cfg(tmp_path, f"m{s}", seed=s) for s in (1, 2, 3)])
    bad = pop.members[1]
    real_wait = bad.pool.step_wait  # a population's members step through step_async / step_wait

    def poisoned():
        res = real_wait()
        if bad.iteration >= 3:
            res.rewards[:] = np.nan
        return res

    bad.pool.step_wait = poisoned
    rows = pop.train()
    pop.close()
    assert [len(r) for r in rows] == [8, 3, 8]
    assert list(pop.failed) == [1] and "non-finite reward" in pop.failed[1]
    assert "checkpoint" in pop.failed[1]
    ck = torch.load(tmp_path / "m2" / "checkpoints" / "latest.pt", weights_only=False)
    assert ck["counters"]["iteration"] == 2  # its last good checkpoint (every 2 iterations)


def test_members_must_share_their_shapes(tmp_path):
    with pytest.raises(ValueError, match="hidden_sizes"):
        PPOPopulation([cfg(tmp_path, "a", seed=1), cfg(tmp_path, "b", seed=2, hidden_sizes=(32,))])
    with pytest.raises(ValueError, match="own run_dir"):
        PPOPopulation([cfg(tmp_path, "a", seed=1), cfg(tmp_path, "a", seed=2)])
    with pytest.raises(ValueError, match="population"):
        PPOTrainer(cfg(tmp_path, "c", seeds=(1, 2)))


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ppobr.cli", *args], capture_output=True, text=True, timeout=300)


def test_cli_seeds_trains_a_population_that_evaluate_plot_and_resume_accept(tmp_path):
    root = tmp_path / "pop"
    common = ["--env", "CartPole-v1", "--num-envs", "1", "--num-steps", "128", "--num-minibatches", "2",
              "--update-epochs", "1", "--total-timesteps", "512", "--run-dir", str(root), "--no-tensorboard"]
    r = _cli("train", *common, "--seeds", "3", "4")
    assert r.returncode == 0, r.stderr
    assert json.loads((root / "population.json").read_text())["members"] == ["seed-3", "seed-4"]
    for s in (3, 4):
        c = json.loads((root / f"seed-{s}" / "config.json").read_text())
        assert c["seed"] == s and c["seeds"] == [] and len(read_metrics(root / f"seed-{s}" / "metrics.jsonl")) == 4
    ev = _cli("evaluate", str(root / "seed-3"), "--episodes", "2")
    assert ev.returncode == 0 and "mean" in ev.stdout
    bad = _cli("evaluate", str(root))
    assert bad.returncode == 2 and "population of 2 runs" in bad.stderr
    for extra in ([], ["--band"]):
        out = tmp_path / f"plot{len(extra)}.png"
        p = _cli("plot", str(root), "-o", str(out), *extra)
        assert p.returncode == 0 and out.stat().st_size > 0, p.stderr
    more = _cli("train", *[a if a != "512" else "1024" for a in common], "--seeds", "3", "4", "--resume")
    assert more.returncode == 0, more.stderr
    assert len(read_metrics(root / "seed-4" / "metrics.jsonl")) == 8
    wrong = _cli("train", *common, "--seeds", "3", "5", "--resume")
    assert wrong.returncode == 2 and "--seeds 3 4" in wrong.stderr


def test_runner_groups_runs_that_share_their_shapes():
    from benchmarks.runner import group_specs
    from benchmarks.suites import expand

    specs = expand("paper", "smoke", tasks=["CartPole-v1"], seeds=3)
    groups = group_specs(specs, population=10)
    sizes = sorted(len(g) for g in groups)
    kl = [g for g in groups if g[0].method.name == "kl-ppo"]
    assert len(kl) == 1 and {s.method.name for s in kl[0]} == {"kl-ppo"}  # one objective per process
    assert sum(sizes) == len(specs) and max(sizes) <= 10
    assert all(len(g) == 1 for g in group_specs(specs, population=1))


def test_runner_population_process_the_ray_backend_uses(tmp_path):
    # the Ray backend runs each population as `python -m benchmarks.runner population FILE`
    from benchmarks.runner import _check_manifest, _execute_group, group_specs
    from benchmarks.suites import expand

    specs = expand("control", "smoke", tasks=["CartPole-v1"], methods=["ppo", "ppobr-plateau"], seeds=2)
    (group,) = group_specs(specs, population=10)
    _check_manifest(tmp_path, "control", "smoke")
    summaries = _execute_group(group, tmp_path, timeout=600)
    assert [s["status"] for s in summaries] == ["ok"] * 4
    assert all(s["population"] == 4 for s in summaries)
    for spec, s in zip(group, summaries):
        run = tmp_path / "runs" / spec.task.name / spec.method.name / f"seed{spec.seed}"
        assert s["global_step"] == 1024 and (run / "output.log").is_file()
        assert not (run / "status.json").exists()


def test_a_populations_envs_step_in_workers_by_default_with_the_same_results(tmp_path, monkeypatch):
    import os

    from ppobr.ppo.vecenv import EnvPool
    from ppobr.ppo.vecenv_async import AsyncEnvPool

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    pop = PPOPopulation([cfg(tmp_path, f"a{s}", seed=s, total_timesteps=2 * 256) for s in (1, 2)])
    try:
        assert all(isinstance(m.pool, AsyncEnvPool) for m in pop.members)
        rows = pop.train()
    finally:
        pop.close()
    assert json.loads((tmp_path / "a1" / "config.json").read_text())["vector_env"] == "async"
    solo = PPOTrainer(cfg(tmp_path, "solo", seed=2, total_timesteps=2 * 256))
    try:
        assert isinstance(solo.pool, EnvPool) and solo.cfg.vector_env == "sync"
        want = solo.train()
    finally:
        solo.close()
    strip = ("time_s", "steps_per_second", "schedule_time_s")
    assert [{k: v for k, v in r.items() if k not in strip} for r in rows[1]] == \
        [{k: v for k, v in r.items() if k not in strip} for r in want]


def test_a_population_over_processes_gives_each_member_the_results_of_one_process(tmp_path):
    from ppobr.ppo.population import ShardedPopulation, population_processes, train_population

    one = PPOPopulation([cfg(tmp_path, f"one{s}", seed=s) for s in (1, 2, 3)])
    rows_one = one.train()
    one.close()
    configs = [cfg(tmp_path, f"sh{s}", seed=s, population_processes=2) for s in (1, 2, 3)]
    assert population_processes(configs) == 2 or (os.cpu_count() or 1) == 1
    sharded = ShardedPopulation(configs, 2)  # members 1 and 3 in one process, 2 in the other
    rows_sh = sharded.train()
    assert not sharded.failed
    for a, b in zip(rows_one, rows_sh):
        same_rows(a, b)
    # each shard stepped its envs in-process and recorded so
    assert json.loads((tmp_path / "sh2" / "config.json").read_text())["vector_env"] == "sync"
    # bad input in a shard stays one clear error: the directories now hold runs
    with pytest.raises(ValueError, match="already holds a run"):
        train_population([cfg(tmp_path, f"sh{s}", seed=s, population_processes=2) for s in (1, 2, 3)])
    with pytest.raises(ValueError, match="population_processes"):
        cfg(tmp_path, "bad", population_processes=-1)
