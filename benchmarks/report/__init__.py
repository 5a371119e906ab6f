"""``python -m benchmarks report RESULTS``: the Markdown report and its figures, from the run
summaries alone (so committed summaries regenerate every number).

One job per module, arrows pointing down:

- :mod:`~benchmarks.report.load`: a results directory's manifest, summaries and re-tests;
- :mod:`~benchmarks.report.measures`: every number the report prints, each defined once (its
  docstring is the definitions the reports' headers point to);
- :mod:`~benchmarks.report.tests`: the paper's claims tested (Mann-Whitney, Wilcoxon, the
  t-test against 2%, Holm over each family) and :func:`analyse`;
- :mod:`~benchmarks.report.render` (the report, section by section),
  :mod:`~benchmarks.report.figures`, :mod:`~benchmarks.report.summary`
  (``python -m benchmarks summary``) and :mod:`~benchmarks.report.formats` (cell formats).
"""

from __future__ import annotations

from benchmarks.report.formats import _digits, _fmt, _p, _pv, _steps
from benchmarks.report.load import load_retests, load_summaries
from benchmarks.report.measures import (
    CLAIMS,
    CONVERGENCE,
    OVERHEAD,
    RETURN,
    VARIANCE,
    TaskStats,
    best_constant,
    detrended_of,
    estimated_detrended_std,
)
from benchmarks.report.render import _clip_binding, build_report
from benchmarks.report.summary import summary_table
from benchmarks.report.tests import (
    ALPHA,
    BEST_CONSTANT,
    Analysis,
    BestConstantTest,
    PooledTest,
    Test,
    adjust,
    analyse,
    best_constant_tests,
    pooled_tests,
    task_tests,
)

__all__ = ["load_summaries", "load_retests", "build_report", "summary_table", "analyse", "Analysis", "TaskStats",
           "Test", "PooledTest", "BestConstantTest", "adjust", "task_tests", "pooled_tests", "best_constant",
           "best_constant_tests", "detrended_of", "estimated_detrended_std", "ALPHA", "BEST_CONSTANT", "CLAIMS",
           "RETURN", "VARIANCE", "CONVERGENCE", "OVERHEAD",
           # cell formats and one section, for the tests and benchmarks/widening.py
           "_digits", "_fmt", "_p", "_pv", "_steps", "_clip_binding"]
