"""``ppobr export``: the folder evaluates to its run's returns without the run directory, holds
what a model card needs, and a missing or corrupted file is one clear error."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("safetensors")

import ppobr  # noqa: E402
from ppobr.checkpoint import CheckpointError  # noqa: E402
from ppobr.cli import main  # noqa: E402
from ppobr.ppo.evaluate import evaluate_policy, evaluate_run  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A tiny CartPole run with observation normalisation (so the statistics matter)."""
    d = tmp_path_factory.mktemp("export") / "run"
    assert main(["train", "--env", "CartPole-v1", "--total-timesteps", "2048", "--num-envs", "2",
                 "--num-steps", "128", "--normalize-obs", "True", "--seed", "7", "--run-dir", str(d),
                 "--no-progress"]) == 0
    return d


def test_exported_policy_returns_what_its_run_returns(run, tmp_path):
    expected = evaluate_run(str(run), episodes=4, seed=123)["returns"]
    out = tmp_path / "exported"
    assert main(["export", str(run), str(out), "--episodes", "2", "--no-video"]) == 0
    # self-contained: a copy of the folder loads with the run directory out of reach
    moved = tmp_path / "elsewhere"
    shutil.copytree(out, moved)
    shutil.rmtree(out)
    hidden = run.with_name("run-hidden")
    run.rename(hidden)
    try:
        policy = ppobr.load_policy(moved)
        assert policy.obs_norm is not None
        assert evaluate_policy(policy, 4, 123) == expected
    finally:
        hidden.rename(run)
    for name in ("model.safetensors", "config.json", "obs_normalization.json", "ppobr_policy.json",
                 "metrics.json", "README.md", "learning_curve.png"):
        assert (moved / name).is_file(), name
    norm = json.loads((moved / "obs_normalization.json").read_text())
    assert set(norm) == {"mean", "var", "count"} and len(norm["mean"]) == 4
    card = (moved / "README.md").read_text()
    metrics = json.loads((moved / "metrics.json").read_text())
    assert card.startswith("---\nlibrary_name: ppobr\n") and "CartPole-v1" in card
    assert f"{metrics['evaluation']['mean_return']:.2f}" in card and "ppobr.load_policy" in card
    assert "no replay video: --no-video" in card


def test_replay_video_or_a_note(run, tmp_path):
    out = tmp_path / "v"
    assert main(["export", str(run), str(out), "--episodes", "1"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    if (out / "replay.mp4").is_file():
        assert (out / "replay.mp4").stat().st_size > 0 and metrics["files"]["replay.mp4"]
    else:  # an env or an install without rendering: the card says why
        assert any(n.startswith("no replay video") for n in metrics["notes"])
        assert "no replay video" in (out / "README.md").read_text()


@pytest.fixture
def exported(run, tmp_path) -> Path:
    out = tmp_path / "e"
    assert main(["export", str(run), str(out), "--episodes", "1", "--no-video"]) == 0
    return out


def test_a_corrupted_weights_file_is_one_error(exported, capsys):
    weights = exported / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF  # one flipped bit in a weight: still a readable file, the wrong network
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="model.safetensors is corrupted"):
        ppobr.load_policy(exported)
    assert main(["evaluate", str(exported), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model.safetensors is corrupted" in err[0] and "ppobr export" in err[0]


@pytest.mark.parametrize("name", ["obs_normalization.json", "config.json", "ppobr_policy.json"])
def test_a_missing_file_is_one_error(exported, name):
    (exported / name).unlink()
    with pytest.raises(CheckpointError, match=f"{name} is missing"):
        ppobr.load_policy(exported)


def test_what_export_refuses(run, tmp_path, capsys):
    marl = tmp_path / "marl"
    marl.mkdir()
    (marl / "config.json").write_text(json.dumps({"kind": "marl"}))
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("")
    for argv, said in ((["export", str(marl), str(tmp_path / "o1")], "single-agent"),
                       (["export", str(run), str(full)], "not an empty folder"),
                       (["export", str(tmp_path / "nothing"), str(tmp_path / "o2")], "not a ppobr run directory")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0], err
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()
