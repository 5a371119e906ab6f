"""The language-model examples run end to end and print their held-out metric before and after
(tiny settings here; at their defaults they take about a minute each, see docs/integrations.md)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

trl = pytest.importorskip("trl")

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str) -> str:
    res = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], capture_output=True,
                         text=True, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


def _check(out: str) -> None:
    m = re.search(r"held-out score .*: before (\d\.\d+), after (\d\.\d+)", out)
    assert m and all(0.0 <= float(x) <= 1.0 for x in m.groups()), out
    assert re.search(r"greedy exact accuracy .*before \d\.\d+, after \d\.\d+", out), out
    assert "{'loss'" not in out  # the summary, not TRL's per-step dicts


def test_grpo_example_runs_and_reports_before_and_after():
    _check(_run("grpo_addition.py", "--steps", "4", "--warmup-steps", "5", "--token-level"))


def test_ppo_example_runs_and_reports_before_and_after():
    # on every TRL line: TRL 1.12's subclass, or beyond it the standalone PPOBRTrainer
    _check(_run("trl_ppo_addition.py", "--iterations", "2", "--warmup-steps", "5"))
