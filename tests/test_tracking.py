"""``--track``: Weights & Biases, offline (``WANDB_MODE=offline``, ``WANDB_DIR=tmp_path``), read back.

W&B writes an offline run to ``WANDB_DIR/wandb/offline-run-<time>-<id>/run-<id>.wandb``: a
LevelDB-style log (32 KiB blocks, each record a 7-byte header: crc32c, length, type) after a
7-byte W&B header, each record a ``wandb_internal_pb2.Record``. :func:`read_offline_runs` reads
it with nothing but the protobuf classes wandb ships, since wandb 0.2x no longer has a Python
reader of its own; no network, no account.
"""

from __future__ import annotations

import builtins
import json
import struct
import sys
import time
from pathlib import Path

import pytest

wandb = pytest.importorskip("wandb")

from ppobr.cli import main  # noqa: E402
from ppobr.runlog import read_metrics, tensorboard_scalars  # noqa: E402
from ppobr.tracking import INSTALL, WANDB_FILE  # noqa: E402

BLOCK = 32 * 1024
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def _records(path: Path) -> list[bytes]:
    raw = path.read_bytes()
    assert raw[:4] == b":W&B", f"{path} is not a W&B log"
    out, part, pos = [], b"", 7
    while pos + 7 <= len(raw):
        if BLOCK - pos % BLOCK < 7:  # a block's tail too short for a header is padding
            pos += BLOCK - pos % BLOCK
            continue
        _crc, length, kind = struct.unpack("<IHB", raw[pos:pos + 7])
        data, pos = raw[pos + 7:pos + 7 + length], pos + 7 + length
        if kind == 0 and length == 0:
            break
        if kind == FULL:
            out.append(data)
        elif kind == FIRST:
            part = data
        elif kind == MIDDLE:
            part += data
        elif kind == LAST:
            out.append(part + data)
    return out


def read_offline_runs(wandb_dir: Path, run_id: str) -> list[dict]:
    """Each offline run (a resumption is another) of ``run_id``, oldest first:
    ``{"run": (id, project, name), "config": {...}, "history": [row, ...]}``."""
    from wandb.proto import wandb_internal_pb2 as pb

    runs = []
    for f in sorted((wandb_dir / "wandb").glob(f"offline-run-*-{run_id}/run-{run_id}.wandb")):
        run: dict = {"config": {}, "history": []}
        for data in _records(f):
            rec = pb.Record()
            rec.ParseFromString(data)
            kind = rec.WhichOneof("record_type")
            if kind == "run":
                run["run"] = (rec.run.run_id, rec.run.project, rec.run.display_name)
                run["config"].update({i.key: json.loads(i.value_json) for i in rec.run.config.update})
            elif kind == "config":
                run["config"].update({i.key: json.loads(i.value_json) for i in rec.config.update})
            elif kind == "history":
                run["history"].append({i.key or "/".join(i.nested_key): json.loads(i.value_json)
                                       for i in rec.history.item})
        runs.append(run)
    return runs


@pytest.fixture(scope="module")
def wandb_dir(tmp_path_factory):
    # one WANDB_DIR per module: wandb reads its settings from the environment once per process
    path = tmp_path_factory.mktemp("wandb")
    with pytest.MonkeyPatch.context() as mp:
        for key, val in {"WANDB_MODE": "offline", "WANDB_DIR": str(path), "WANDB_SILENT": "true",
                         "WANDB_DISABLE_GIT": "true"}.items():
            mp.setenv(key, val)
        yield path


@pytest.fixture
def offline(wandb_dir, tmp_path):
    """(WANDB_DIR, a fresh directory for the test's runs); runs are found by their ids."""
    return wandb_dir, tmp_path


def _tb_scalars(run_dir: Path) -> dict[str, dict[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {tag: {e.step: e.value for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}


def _assert_holds_every_row(history: list[dict], run_dir: Path) -> None:
    rows = read_metrics(run_dir)
    assert rows and len(history) == len(rows)
    tb = _tb_scalars(run_dir)
    for row, got in zip(rows, history):
        want = tensorboard_scalars(row)
        assert want, row
        assert got["global_step"] == row["global_step"] and got["iteration"] == row["iteration"]
        for key, val in want.items():
            assert got[key] == pytest.approx(val, rel=1e-12), key
            assert tb[key][row["global_step"]] == pytest.approx(val, rel=1e-6), key  # TensorBoard's float32
    # nothing TensorBoard got is missing from W&B
    logged = set().union(*history)
    assert set(tb) <= logged, sorted(set(tb) - logged)


def test_train_tracks_config_and_every_scalar_and_resumes_the_same_run(offline):
    wb, tmp = offline
    run_dir = tmp / "run"
    common = ["--env", "CartPole-v1", "--num-envs", "2", "--num-steps", "64", "--run-dir", str(run_dir),
              "--no-progress", "--checkpoint-every", "1", "--track", "--wandb-project", "ppobr-test"]
    assert main(["train", *common, "--total-timesteps", "256", "--run-name", "cartpole-a"]) == 0
    run_id = json.loads((run_dir / WANDB_FILE).read_text())["id"]
    (first,) = read_offline_runs(wb, run_id)
    assert first["run"] == (run_id, "ppobr-test", "cartpole-a")
    assert first["config"]["env"] == "CartPole-v1" and first["config"]["num_envs"] == 2
    assert first["config"]["track"] is True and first["config"]["kind"] == "ppo"
    assert "train/epsilon" in first["history"][0] and "charts/episode_return_mean" in set().union(*first["history"])
    _assert_holds_every_row(first["history"], run_dir)

    # --resume with a larger budget continues the same W&B run (wandb names an offline run's
    # directory by the second it starts: a resume within the same second would share it)
    time.sleep(1.1)
    assert main(["train", *common, "--total-timesteps", "512", "--resume", "--run-name", "cartpole-a"]) == 0
    assert json.loads((run_dir / WANDB_FILE).read_text())["id"] == run_id
    runs = read_offline_runs(wb, run_id)
    assert len(runs) == 2 and runs[1]["run"][0] == run_id
    assert [h["global_step"] for h in runs[1]["history"]] == [384, 512]
    assert [h["global_step"] for h in runs[0]["history"] + runs[1]["history"]] == \
        [r["global_step"] for r in read_metrics(run_dir)]


def test_train_marl_tracks_every_scalar(offline):
    wb, tmp = offline
    run_dir = tmp / "marl"
    argv = ["train-marl", "--env", "ppobr.marl.toy", "--total-timesteps", "64", "--num-envs", "2",
            "--num-steps", "16", "--num-minibatches", "2", "--hidden-size", "16", "--run-dir", str(run_dir),
            "--no-progress", "--track"]
    assert main(argv) == 0
    run_id = json.loads((run_dir / WANDB_FILE).read_text())["id"]
    (run,) = read_offline_runs(wb, run_id)
    assert run["run"] == (run_id, "ppobr", "marl")  # the default project; the run directory's name
    assert run["config"]["kind"] == "marl" and run["config"]["env"].startswith("ppobr.marl.toy")
    assert any(k.startswith("train/epsilon/") for k in run["history"][0])  # one threshold per agent
    _assert_holds_every_row(run["history"], run_dir)


@pytest.mark.slow  # renders and encodes an episode: about 15 s on a loaded 2-core machine
def test_evaluate_logs_its_returns_and_video_to_the_run(offline):
    pytest.importorskip("moviepy")
    wb, tmp = offline
    run_dir = tmp / "run"
    assert main(["train", "--env", "CartPole-v1", "--num-envs", "2", "--num-steps", "64", "--total-timesteps",
                 "128", "--run-dir", str(run_dir), "--no-progress", "--track"]) == 0
    run_id = json.loads((run_dir / WANDB_FILE).read_text())["id"]
    video = tmp / "video"
    assert main(["evaluate", str(run_dir), "--episodes", "1", "--video", str(video), "--track"]) == 0
    assert list(video.rglob("*.mp4"))
    runs = read_offline_runs(wb, run_id)
    assert len(runs) == 2
    rows = runs[1]["history"]
    assert any("eval/mean_return" in r and r["global_step"] == 128 for r in rows)
    media = [r for r in rows if r.get("videos/evaluate/_type") == "video-file"]  # a nested value, by its keys
    assert len(media) == 1 and media[0]["global_step"] == 128 and media[0]["videos/evaluate/size"] > 0
    files = list((wb / "wandb").glob(f"offline-run-*-{run_id}/files/media/videos/**/*.mp4"))
    assert files, "the video file is kept with the offline run"


@pytest.fixture
def no_wandb(monkeypatch):
    real = builtins.__import__

    def refuse(name, *args, **kwargs):
        if name == "wandb" or name.startswith("wandb."):
            raise ImportError("No module named 'wandb'")
        return real(name, *args, **kwargs)

    monkeypatch.delitem(sys.modules, "wandb", raising=False)
    monkeypatch.setattr(builtins, "__import__", refuse)


@pytest.mark.parametrize("argv", [
    ["train", "--env", "CartPole-v1", "--track"],
    ["train-marl", "--env", "ppobr.marl.toy", "--track"],
    ["compare", "--env", "CartPole-v1", "--schedules", "ppo", "ppobr", "--seeds", "2", "--track"],
], ids=["train", "train-marl", "compare"])
def test_track_without_wandb_is_one_line_naming_the_pip_command(no_wandb, tmp_path, capsys, argv):
    out = tmp_path / "out"
    flag = ["--out", str(out)] if argv[0] == "compare" else ["--run-dir", str(out)]
    assert main([*argv, *flag]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: --track logs to Weights & Biases, which is not installed: {INSTALL}"]
    assert not out.exists(), "nothing is written before the refusal"


def test_compare_passes_tracking_to_every_run_without_making_it_a_setting():
    import argparse

    from ppobr.experiments.compare import CompareMethod, CompareRun, CompareTask, _settings

    flags = ("--track", "--wandb-project", "p", "--run-name", "exp")
    run = CompareRun(CompareTask("CartPole-v1", "gym", "CartPole-v1"), CompareMethod("ppo", "ppo"), 3, 1000,
                     ("--num-envs", "2"), flags)
    cmd = run.command("RESULTS/runs/CartPole-v1/ppo/seed3")
    assert tuple(cmd[-len(flags):]) == flags  # the same for every run: populations still form
    assert "--track" not in json.dumps(run.to_dict())
    args = argparse.Namespace(marl=False, total_timesteps=1000)
    assert _settings(args, ["--num-envs", "2"])["passthrough"] == ["--num-envs", "2"]


def test_run_names(tmp_path):
    from ppobr.tracking import run_name

    compare = tmp_path / "out" / "runs" / "CartPole-v1" / "ppo" / "seed3"
    assert run_name(compare, {}) == "CartPole-v1__ppo__seed3"
    assert run_name(compare, {"run_name": "exp"}) == "exp__CartPole-v1__ppo__seed3"
    pop = tmp_path / "CartPole-v1__ppobr__1-2__20260101"
    pop.mkdir()
    (pop / "population.json").write_text("{}")
    assert run_name(pop / "seed-2", {}) == "CartPole-v1__ppobr__1-2__20260101__seed-2"
    assert run_name(pop / "seed-2", {"run_name": "x"}) == "x__CartPole-v1__ppobr__1-2__20260101__seed-2"
    assert run_name(tmp_path / "mine", {}) == "mine"
    assert run_name(tmp_path / "mine", {"run_name": "x"}) == "x"


@pytest.mark.slow  # a TRL example end to end: about a minute (three on a loaded 2-core machine)
def test_trl_example_honours_report_to(tmp_path):
    import os
    import subprocess

    pytest.importorskip("trl")
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(tmp_path), "WANDB_SILENT": "true"}
    res = subprocess.run([sys.executable, str(root / "examples" / "grpo_addition.py"), "--steps", "4",
                          "--warmup-steps", "5", "--report-to", "wandb"], capture_output=True, text=True,
                         timeout=900, cwd=root, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    (run_dir,) = (tmp_path / "wandb").glob("offline-run-*")
    (run,) = read_offline_runs(tmp_path, run_dir.name.rsplit("-", 1)[1])
    logged = set().union(*run["history"])
    assert "train/epsilon" in logged and "train/reward" in logged  # ours beside TRL's own
