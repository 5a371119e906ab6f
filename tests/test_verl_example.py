"""examples/verl on the CPU, with verl's own code (issue 50, item 4): ``run_ppobr.sh``'s command
line composes with verl's ``ppo_trainer`` config and passes verl's ``validate_config`` and
ppobr_verl's checks; ``prepare.py``'s rows load through verl's RL dataset and are scored through
verl's custom-reward loader; the driver's TaskRunner builds PPO-BR's trainer. Generation (vLLM or
SGLang) needs a GPU, so nothing here trains. Needs verl (``.ci/verl``); skipped elsewhere."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

pytest.importorskip("verl")

from hydra import compose, initialize_config_dir  # noqa: E402

from ppobr_verl import main as verl_main  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "verl"


def _overrides(**env: str) -> list[str]:
    """The Hydra overrides ``run_ppobr.sh`` passes, its shell variables filled in."""
    text = (EXAMPLE / "run_ppobr.sh").read_text()
    body = text.split("python -m ppobr_verl.main \\\n", 1)[1].split('"$@"', 1)[0]
    values = {"HERE": str(EXAMPLE), "EXPERIMENT": "test", **env}
    return shlex.split(re.sub(r"\$(\w+)", lambda m: values[m.group(1)], body).replace("\\\n", " "))


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """prepare.py's data, and a tiny chat Llama where SmolLM2's folder would be."""
    import importlib.util

    from ppobr_trl.toy import save_chat_llama

    spec = importlib.util.spec_from_file_location("verl_prepare", EXAMPLE / "prepare.py")
    prepare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prepare)
    out = tmp_path_factory.mktemp("ppobr_verl")
    prepare.write_data(out, train=64, test=16, seed=0)
    save_chat_llama(out / "model")
    return out


def _config(prepared, *extra: str, schedule: str = "ppobr"):
    overrides = _overrides(DATA=str(prepared), MODEL=str(prepared / "model"), SCHEDULE=schedule)
    with initialize_config_dir(config_dir=verl_main.config_dir(), version_base=None):
        return compose(config_name="ppo_trainer", overrides=[*overrides, *extra])


ENV = {"VERL_USE_EXTERNAL_MODULES": "ppobr_verl.worker"}


def test_the_launch_composes_and_validates(prepared):
    from verl.trainer.ppo.utils import need_critic, need_reference_policy
    from verl.utils.config import validate_config

    cfg = _config(prepared)
    assert cfg.actor_rollout_ref.actor.policy_loss.loss_mode == "ppobr"
    assert cfg.algorithm.adv_estimator == "gae" and need_critic(cfg)
    hook = verl_main.check_config(cfg, environ=ENV)
    assert hook.thresholds() == pytest.approx({"low": 0.2, "high": 0.2})  # PPO-BR starts at eps0
    validate_config(config=cfg, use_reference_policy=need_reference_policy(cfg), use_critic=need_critic(cfg))
    verl_main.forward_worker_module(cfg)
    assert cfg.ray_kwargs.ray_init.runtime_env.env_vars.VERL_USE_EXTERNAL_MODULES == "ppobr_verl.worker"
    # a schedule spec travels through the +ppobr group
    assert verl_main.check_config(_config(prepared, schedule="0.3"), environ=ENV).thresholds()["low"] == 0.3


@pytest.mark.parametrize("change, message", [
    (["trainer.use_v1=True"], "trainer.use_v1=False"),
    (["actor_rollout_ref.actor.policy_loss.loss_mode=vanilla"], "loss_mode=vanilla"),
    (["+ppobr.lambda=0.5"], "unknown key(s) in the ppobr group: lambda"),
    (["+ppobr.vocab_size=null", "+ppobr.entropy_normaliser=log_vocab"], None),
])
def test_what_the_launch_refuses(prepared, change, message):
    cfg = _config(prepared, *[c for c in change if not c.startswith("+ppobr.entropy")])
    if message is None:  # log_vocab without a vocabulary: the hook's own message
        from omegaconf import open_dict

        with open_dict(cfg):
            cfg.ppobr.entropy_normaliser = "log_vocab"
        message = "needs vocab_size"
    with pytest.raises(ValueError, match=re.escape(message)):
        verl_main.check_config(cfg, environ=ENV)


def test_without_the_worker_module_it_says_so(prepared):
    with pytest.raises(ValueError, match="VERL_USE_EXTERNAL_MODULES=ppobr_verl.worker"):
        verl_main.check_config(_config(prepared), environ={})
    with pytest.raises(ValueError, match="unknown"):
        verl_main.check_config(_config(prepared, schedule="no-such-rule"), environ=ENV)


def test_the_data_loads_and_scores_through_verl(prepared):
    from verl.trainer.ppo.reward import get_custom_reward_fn
    from verl.trainer.ppo.utils import create_rl_dataset
    from verl.utils import hf_tokenizer

    cfg = _config(prepared)
    tok = hf_tokenizer(str(prepared / "model"))
    data = create_rl_dataset(cfg.data.train_files, cfg.data, tok, None, is_train=True)
    assert len(data) == 64
    row = data[0]
    assert row["data_source"] == "ppobr/chat_arith"
    truth = row["reward_model"]["ground_truth"]
    score = get_custom_reward_fn(cfg)
    assert score(data_source="ppobr/chat_arith", solution_str=truth, ground_truth=truth) == pytest.approx(1.2)
    assert score(data_source="ppobr/chat_arith", solution_str=f"1 + 1 = {truth}",
                 ground_truth=truth) == pytest.approx(1.0)
    assert score(data_source="ppobr/chat_arith", solution_str="7", ground_truth="8") == pytest.approx(0.2)


def test_the_task_runner_builds_ppobrs_trainer(prepared, monkeypatch):
    """The runner's ``run`` is verl's, with the trainer it constructs swapped for PPO-BR's (the
    legacy ``RayPPOTrainer`` with the mixin in front, carrying the config's hook), and restored."""
    from verl.trainer import main_ppo_v0
    from verl.trainer.ppo.ray_trainer import RayPPOTrainer

    from ppobr_verl.trainer import PPOBRTrainerMixin

    built = {}

    def verls_run(self, config):  # stands in for verl's TaskRunner.run: it constructs the trainer
        make = main_ppo_v0.RayPPOTrainer  # what verl's run calls with its arguments
        built["cls"], built["hook"] = make.func, make.keywords["ppobr_hook"]
        return "trained"

    monkeypatch.setattr(main_ppo_v0.TaskRunner.__ray_actor_class__, "run", verls_run)
    runner = verl_main.PPOBRTaskRunner.__new__(verl_main.PPOBRTaskRunner)
    assert runner.run(_config(prepared, schedule="ppobr:lambda1=0.7")) == "trained"
    assert built["cls"].__mro__[1:3] == (PPOBRTrainerMixin, RayPPOTrainer)
    assert built["hook"].schedule.lambda1 == 0.7
    assert main_ppo_v0.RayPPOTrainer is RayPPOTrainer  # put back afterwards


def test_the_command_line_refuses_before_ray_starts(tmp_path):
    """``python -m ppobr_verl.main`` as a run starts it (VERL_USE_EXTERNAL_MODULES set, so that
    importing verl imports the worker module: ppobr_verl must import cleanly that way round),
    stopping with one line at verl's default v1 trainer."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "VERL_USE_EXTERNAL_MODULES": "ppobr_verl.worker",
           "PYTHONPATH": os.pathsep.join([str(EXAMPLE.parents[1] / "integrations"), os.environ.get("PYTHONPATH", "")])}
    args = ["actor_rollout_ref.actor.policy_loss.loss_mode=ppobr", f"hydra.run.dir={tmp_path}"]
    done = subprocess.run([sys.executable, "-m", "ppobr_verl.main", *args], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 1, done.stderr[-2000:]
    assert done.stderr.strip().splitlines()[-1] == ("ppobr_verl: PPO-BR hooks verl's RayPPOTrainer loop: set "
                                                    "trainer.use_v1=False")


def test_the_device_checks_verl_step_times_both_losses_on_one_batch():
    """``python -m benchmarks.device_check --only verl``: verl's ``vanilla`` and our ``ppobr`` loss
    each run the same actor update; the hook's thresholds are what the ppobr updates clipped with."""
    import ppobr_verl
    from benchmarks.device_check import verl_step

    out = verl_step("cpu", quick=True, repeats=2)
    assert out["response_tokens"] == 64 and out["repeats"] == 2
    for mode in ("vanilla", "ppobr"):
        assert out[mode]["tokens_per_s"] > 0 and out[mode]["median_s"] > 0
    assert out["ppobr_overhead"] == out["ppobr"]["median_s"] / out["vanilla"]["median_s"] - 1
    low = ppobr_verl.installed().low
    assert 0 < low < 1 and low != 0.2  # PPO-BR's threshold after its steps, not the constant
