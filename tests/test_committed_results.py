"""The committed benchmark results regenerate from their run summaries alone.

Every ``benchmarks/results/*`` directory with a ``suite.json`` holds the summaries of its runs and
the report built from them; the results table of docs/results.md is the output of ``benchmarks
summary`` over the small-scale directories, and the README's headline table is a piece of that
output. If a report or either document drifts from the summaries (edited by hand, or left behind
by a change to the analysis), these fail.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from benchmarks.report import build_report, summary_table

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
SUITE_DIRS = sorted(p.parent.name for p in RESULTS.glob("*/suite.json"))
SMALL_DIRS = ["small-control", "small-mujoco", "small-humanoid", "small-marl", "small-lm"]


def test_the_small_results_are_committed():
    assert set(SMALL_DIRS) <= set(SUITE_DIRS)


@pytest.mark.parametrize("name", SUITE_DIRS)
def test_committed_report_regenerates_from_its_summaries(tmp_path, name):
    src = RESULTS / name
    dst = tmp_path / name
    dst.mkdir()
    shutil.copy(src / "suite.json", dst / "suite.json")
    shutil.copytree(src / "summaries", dst / "summaries")
    report = build_report(dst)
    assert report.read_text() == (src / "report.md").read_text(), (
        f"benchmarks/results/{name}/report.md differs from what its summaries give; "
        f"regenerate it with `python -m benchmarks report benchmarks/results/{name}`")
    made = sorted(p.name for p in (dst / "figures").glob("*.png"))
    assert made == sorted(p.name for p in (src / "figures").glob("*.png"))


def _summary() -> str:
    return summary_table([RESULTS / d for d in SMALL_DIRS])


SUMMARY_COMMAND = "`python -m benchmarks summary " + " ".join(f"benchmarks/results/{d}" for d in SMALL_DIRS) + "`"


def test_results_table_is_the_summary_of_the_committed_runs():
    results = (ROOT / "docs" / "results.md").read_text()
    assert _summary().strip() in results, f"docs/results.md's results table differs from {SUMMARY_COMMAND}"


def test_readme_headline_table_is_the_pooled_single_agent_summary():
    table = _summary()
    start = table.index("Pooled over the 6 gym tasks")
    first = table.index("| method |", start)
    end = table.find("\n\n", first)
    pooled = table[first:end if end >= 0 else len(table)].strip()
    assert pooled.count("\n") >= 3 and "| kl-ppo |" in pooled, pooled  # not an empty slice
    assert pooled in (ROOT / "README.md").read_text(), (
        f"README's headline table differs from the gym pooled table of {SUMMARY_COMMAND}")
