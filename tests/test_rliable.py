"""ppobr's statistics (``ppobr/experiments/stats.py``, which the benchmark report uses) give
rliable's numbers, on the committed results: IQM, probability of improvement and performance
profiles exactly, the stratified bootstrap 95% CI within Monte-Carlo error.

The scores are the normalised final returns per task, built as ``benchmarks/report.py`` builds
them for its aggregate table. ``small-control`` and ``small-mujoco`` have 3 or 5 runs per task
(IQMs over 9, 15, 6 and 10 runs, so ``n mod 4`` of 1, 3 and 2; small-lm's 8 runs give 0, where
trimming a whole number of runs is exact); ``learning`` has ties (all CartPole runs at 500, so
normalised 1.0); ``small-lm`` has unequal runs per task (5 on lm-arith-cold, 3 on lm-arith),
which rliable's ``(num_runs, num_tasks)`` matrix cannot hold: there we hand rliable the per-task arrays its own way (its
bootstrap takes a list of arrays of different lengths; its probability of improvement is a mean
of per-task terms) and skip the profile, which rliable only defines on the matrix.

rliable 1.2 needs ``arch<8``, and arch 7.x does not import under pandas 3, which the main
environment has (datasets, for TRL); so rliable is not in the ``test`` extra but in its own,
``rliable``, which bounds pandas below 3, and CI runs this file in a venv of its own
(``.ci/rliable``). Elsewhere it skips.
"""

from __future__ import annotations

import functools
import itertools
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rliable")
try:
    from rliable import library as rly
    from rliable import metrics as rlm
except TypeError as e:  # arch<8 (rliable's bound) against pandas>=3: an environment mismatch
    pytest.skip(f"rliable is installed but cannot import its arch ({e}); "
                'install it with `pip install -e ".[rliable,test]"`, which bounds pandas<3',
                allow_module_level=True)

from benchmarks.report import TaskStats, load_summaries  # noqa: E402
from ppobr.experiments import stats  # noqa: E402

RESULTS = Path(__file__).resolve().parent.parent / "benchmarks" / "results"
DIRS = ["small-control", "small-mujoco", "learning", "small-lm"]
Scores = dict[str, dict[str, list[float]]]  # method -> task -> normalised score of each run


@functools.cache
def normalised_scores(name: str) -> Scores:
    """method -> task -> scores, exactly as ``build_report`` fills ``norm_scores``."""
    _, rows = load_summaries(RESULTS / name)
    by_task: dict[str, list[dict]] = {}
    for r in rows:
        by_task.setdefault(r["task"], []).append(r)
    out: Scores = {}
    for task, runs in by_task.items():
        ts = TaskStats(task, runs)
        for m in ts.by_method:
            out.setdefault(m, {})[task] = [ts.norm(f) for f in ts.method_row(m)["finals"]]
    return out


def matrix(by_task: dict[str, list[float]]) -> np.ndarray | None:
    """rliable's ``(num_runs, num_tasks)`` layout, tasks sorted; None if the run counts differ."""
    cols = [by_task[t] for t in sorted(by_task)]
    return np.array(cols, float).T if len({len(c) for c in cols}) == 1 else None


def per_task(by_task: dict[str, list[float]]) -> list[np.ndarray]:
    """One ``(num_runs_t, 1)`` array per task, tasks sorted: rliable's layout for unequal counts."""
    return [np.asarray(by_task[t], float)[:, None] for t in sorted(by_task)]


def rliable_iqm(by_task: dict[str, list[float]]) -> float:
    m = matrix(by_task)
    # aggregate_iqm trims over all entries (axis=None), so the pooled runs are its input either way
    return float(rlm.aggregate_iqm(m if m is not None else np.concatenate(per_task(by_task))))


@pytest.fixture
def np_global_seed():
    """rliable's bootstrap draws from numpy's global RandomState: seed it, then put it back."""
    state = np.random.get_state()
    np.random.seed(0)
    yield
    np.random.set_state(state)


def test_the_data_exercises_what_the_docstring_says():
    assert matrix(normalised_scores("small-lm")["trl-ppo"]) is None  # unequal runs per task
    cart = normalised_scores("learning")
    assert cart["ppo"]["CartPole-v1"] == cart["ppobr-plateau"]["CartPole-v1"] == [1.0, 1.0, 1.0]


def test_iqm_is_rliables_for_every_n_mod_4():
    rng = np.random.default_rng(0)
    for n in range(1, 14):
        x = rng.normal(size=n)
        assert stats.iqm(x) == pytest.approx(rlm.aggregate_iqm(x[:, None]), rel=1e-12, abs=1e-12), n


@pytest.mark.parametrize("name", DIRS)
def test_iqm_is_rliables(name):
    for m, by_task in normalised_scores(name).items():
        ours = stats.iqm([s for t in by_task for s in by_task[t]])
        assert ours == pytest.approx(rliable_iqm(by_task), rel=1e-12, abs=1e-12), m


def rliable_poi(x: dict[str, list[float]], y: dict[str, list[float]]) -> float:
    mx, my = matrix(x), matrix(y)
    if mx is not None and my is not None:
        return float(rlm.probability_of_improvement(mx, my))
    # rliable's definition is the mean over tasks of a per-task term: take it task by task
    return float(np.mean([rlm.probability_of_improvement(a, b) for a, b in zip(per_task(x), per_task(y))]))


def test_probability_of_improvement_counts_ties_as_rliable_does():
    # not array_equal, so rliable goes through Mann-Whitney's U, which counts a tie as 1/2
    x, y = {"t": [1.0, 1.0, 2.0], "u": [0.5, 0.5]}, {"t": [1.0, 2.0, 2.0], "u": [0.5, 0.2]}
    assert stats.probability_of_improvement(x, y) == pytest.approx(rliable_poi(x, y), abs=1e-12)


@pytest.mark.parametrize("name", DIRS)
def test_probability_of_improvement_is_rliables(name):
    scores = normalised_scores(name)
    for a, b in itertools.permutations(scores, 2):
        assert set(scores[a]) == set(scores[b])  # rliable needs the same tasks; these have them
        ours = stats.probability_of_improvement(scores[a], scores[b])
        assert ours == pytest.approx(rliable_poi(scores[a], scores[b]), abs=1e-12), (a, b)


@pytest.mark.parametrize("name", ["small-control", "small-mujoco", "learning"])
def test_performance_profiles_are_rliables(name, np_global_seed):
    for m, by_task in normalised_scores(name).items():
        mat = matrix(by_task)
        assert mat is not None, m
        # the report's figure grid, plus every score itself: a run exactly at tau is not above it
        taus = np.unique(np.concatenate([np.linspace(-0.1, 1.05, 60), mat.ravel()]))
        # create_performance_profile also bootstraps a CI around each point; we only need the points
        profile, _ = rly.create_performance_profile({m: mat}, taus, reps=2)
        ours = stats.performance_profile(mat.ravel(), taus)
        np.testing.assert_allclose(ours, profile[m], rtol=0, atol=1e-12, err_msg=m)


REPS = 20_000
LEVEL = 0.025  # each tail of the 95% interval
# Monte-Carlo tolerance. Each endpoint is the empirical LEVEL (1 - LEVEL) quantile of REPS
# bootstrap IQMs. If both libraries resample alike, they estimate the same quantile of the same
# distribution, and the level each estimate lands on is off by binomial noise,
# sd = sqrt(LEVEL (1 - LEVEL) / REPS) = 0.0011. So each lies, but for a chance of 6e-5, between
# the quantiles at LEVEL -+ 4 sd, and the two agree within the distance between those quantiles,
# which we read off ppobr's own bootstrap (same REPS). The tolerance is in score units and follows
# the distribution's shape: 0.001-0.008 here where it is smooth, up to the gap between atoms
# where few runs make it discrete (0.013 on small-lm), exactly 0 on an atom (the CartPole runs at
# 1.0). A definition off by fractional trimming, as ours was, moves the small-control `ppo` low
# endpoint by 0.012 against a tolerance of 0.003, so the check can tell.
DELTA = 4 * np.sqrt(LEVEL * (1 - LEVEL) / REPS)
BOOTSTRAPPED = [("small-control", "ppo"), ("small-control", "ppobr-plateau"), ("small-control", "kl-ppo"),
                ("small-mujoco", "ppo"), ("learning", "ppobr-plateau"), ("small-lm", "trl-ppo"),
                ("small-lm", "ppobr-ppo")]


@pytest.mark.parametrize("name,method", BOOTSTRAPPED)
def test_stratified_bootstrap_ci_agrees_with_rliable(name, method, np_global_seed):
    by_task = dict(sorted(normalised_scores(name)[method].items()))
    mat = matrix(by_task)
    if mat is not None:
        point, ci = rly.get_interval_estimates({method: mat}, lambda s: np.array([rlm.aggregate_iqm(s)]),
                                               reps=REPS, confidence_interval_size=0.95)
    else:  # independent resampling of each task's array: stratified by task, as ours is
        point, ci = rly.get_interval_estimates(
            {method: per_task(by_task)}, lambda *t: np.array([rlm.aggregate_iqm(np.concatenate(t))]),
            reps=REPS, confidence_interval_size=0.95)
    theirs_lo, theirs_hi = ci[method][:, 0]

    ours, lo, hi = stats.stratified_bootstrap_ci(by_task, reps=REPS, alpha=2 * LEVEL)
    _, lo_out, hi_out = stats.stratified_bootstrap_ci(by_task, reps=REPS, alpha=2 * (LEVEL - DELTA))
    _, lo_in, hi_in = stats.stratified_bootstrap_ci(by_task, reps=REPS, alpha=2 * (LEVEL + DELTA))
    assert ours == pytest.approx(point[method][0], rel=1e-12, abs=1e-12)
    assert abs(lo - theirs_lo) <= (lo_in - lo_out) + 1e-9, (lo, theirs_lo, lo_in - lo_out)
    assert abs(hi - theirs_hi) <= (hi_out - hi_in) + 1e-9, (hi, theirs_hi, hi_out - hi_in)
