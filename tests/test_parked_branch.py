"""Runs in flight travel on a replaced side branch, never in main's history (issue 49 item 5)."""

from __future__ import annotations

import json
import subprocess
from types import SimpleNamespace

from ppobr.experiments.parked import fetch_parked, park, parked_path, publish_parked


def _git(repo, *args):
    return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, check=True).stdout.strip()


def _spec(seed):
    return SimpleNamespace(task=SimpleNamespace(name="CartPole-v1"), method=SimpleNamespace(name="ppo"), seed=seed)


def test_parked_archives_replace_the_side_branch_and_come_back_in_a_clone(tmp_path):
    repo = tmp_path / "repo"
    results = repo / "benchmarks" / "results" / "s"
    results.mkdir(parents=True)
    _git(repo, "init", "-q", "-b", "main")
    _git(repo, "config", "user.email", "t@t")
    _git(repo, "config", "user.name", "t")
    (results / "suite.json").write_text("{}")
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "main")
    for seed in (1, 2):  # two runs in flight, each with a checkpoint and no summary
        ck = results / "runs" / "CartPole-v1" / "ppo" / f"seed{seed}" / "checkpoints"
        ck.mkdir(parents=True)
        (ck / "latest.pt").write_bytes(b"checkpoint %d" % seed)
    assert len(park(results)) == 2
    first = _git(repo, "rev-parse", "parked")
    assert _git(repo, "rev-list", "--count", "parked") == "1"  # no parent: nothing accumulates
    assert _git(repo, "ls-tree", "-r", "--name-only", "parked").splitlines() == [
        "benchmarks/results/s/parked/CartPole-v1__ppo__seed1.tar.gz",
        "benchmarks/results/s/parked/CartPole-v1__ppo__seed2.tar.gz"]
    assert _git(repo, "ls-tree", "-r", "--name-only", "main") == "benchmarks/results/s/suite.json"
    # a fresh clone has no archive on disk: the runner takes it from the branch
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True)
    there = clone / "benchmarks" / "results" / "s"
    got = fetch_parked(there, _spec(2))
    assert got == parked_path(there, _spec(2)) and got.read_bytes() == parked_path(results, _spec(2)).read_bytes()
    # seed 1 finishes: the next park replaces the branch with seed 2's archive alone
    (results / "summaries").mkdir()
    (results / "summaries" / "CartPole-v1__ppo__seed1.json").write_text(json.dumps({"status": "ok"}))
    park(results)
    assert _git(repo, "rev-parse", "parked") != first and _git(repo, "rev-list", "--count", "parked") == "1"
    assert _git(repo, "ls-tree", "-r", "--name-only", "parked") == \
        "benchmarks/results/s/parked/CartPole-v1__ppo__seed2.tar.gz"
    assert fetch_parked(results, _spec(1)) is None


def test_outside_a_checkout_there_is_no_branch(tmp_path):
    assert publish_parked(tmp_path) is None
