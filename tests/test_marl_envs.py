"""Multi-agent envs: every env the tests use passes PettingZoo's API test; bad input is refused."""

import json
import sys
import types

import numpy as np
import pytest

from ppobr.cli import main as ppobr_main
from ppobr.marl.envs import check_parallel_api, describe_env, load_env_factory
from ppobr.marl.vecenv import AgentNameError, MultiAgentVecEnv

ENVS = [
    ("mpe2.simple_spread", {}),
    ("pettingzoo.sisl.multiwalker", {}),
    ("pettingzoo.butterfly.knights_archers_zombies", {"max_cycles": 100}),
    ("ppobr.marl.toy", {"n_actions": [2, 5, 3], "obs_dims": [4, 5, 3], "die_at": {"agent_1": 3}}),
]


@pytest.mark.smoke
@pytest.mark.parametrize("path,kwargs", ENVS, ids=[p for p, _ in ENVS])
def test_envs_pass_parallel_api_test(path, kwargs):
    check_parallel_api(load_env_factory(path, kwargs), num_cycles=120)


def test_describe_env_reads_spaces_and_state():
    spread = describe_env(load_env_factory("mpe2.simple_spread")())
    assert spread.agents == ("agent_0", "agent_1", "agent_2")
    assert spread.obs_dims == (18, 18, 18) and spread.discrete and spread.action_dims == (5, 5, 5)
    assert spread.state_dim == 54
    walker = describe_env(load_env_factory("pettingzoo.sisl.multiwalker")())
    assert not walker.discrete and walker.action_dims == (4, 4, 4)
    assert walker.action_low[0] == (-1.0,) * 4
    kaz = describe_env(load_env_factory("pettingzoo.butterfly.knights_archers_zombies")())
    assert kaz.obs_dims == (27 * 5,) * 4 and kaz.state_dim == 26 * 4
    toy = describe_env(load_env_factory("ppobr.marl.toy", {"n_actions": [2, 5], "obs_dims": [4, 5]})())
    assert toy.obs_dims == (4, 5) and toy.action_dims == (2, 5) and toy.max_entropy(1) == pytest.approx(np.log(5))


def test_env_path_that_does_not_import():
    with pytest.raises(ImportError, match="cannot import env module 'no_such_pkg.env_v1'"):
        load_env_factory("no_such_pkg.env_v1")


def test_aec_only_env_is_refused(monkeypatch):
    mod = types.ModuleType("fake_aec_only_v0")
    mod.env = lambda **kw: None
    monkeypatch.setitem(sys.modules, "fake_aec_only_v0", mod)
    with pytest.raises(ValueError, match="AEC-only"):
        load_env_factory("fake_aec_only_v0")


def test_aec_env_from_a_factory_is_refused():
    make = load_env_factory("mpe2.simple_spread:env")  # the AEC constructor
    with pytest.raises(ValueError, match="AEC env"):
        make()


def test_unsupported_spaces_are_refused():
    with pytest.raises(ValueError, match="only Box observations"):
        describe_env(load_env_factory("ppobr.marl.toy", {"dict_obs": True})())


def test_bad_env_kwargs_are_refused():
    with pytest.raises(ValueError, match="fix --env-kwargs"):
        load_env_factory("mpe2.simple_spread", {"no_such_kwarg": 1})()


def test_agent_names_that_change_across_resets_are_refused():
    make = load_env_factory("ppobr.marl.toy", {"rename_on_reset": True, "max_cycles": 2})
    spec = describe_env(make())  # described after a reset with seed 0: agent_0, agent_1
    assert spec.agents == ("agent_0", "agent_1")
    vec = MultiAgentVecEnv(make, 1, spec, seed=0)
    with pytest.raises(AgentNameError, match="possible_agents"):
        vec.reset()
        for _ in range(40):  # some reset within 20 episodes draws an odd seed and renames
            vec.step(np.zeros((1, 2), np.int64))


@pytest.mark.parametrize("argv,message", [
    (["--env", "no_such_pkg.env_v1"], "cannot import env module"),
    (["--env", "mpe2.simple_spread:env"], "AEC env"),
    (["--env", "ppobr.marl.toy", "--env-kwargs", '{"text_key": true}'], "'mission' is a Text space"),
    (["--env", "ppobr.marl.toy", "--env-kwargs", '{"rename_on_reset": true, "max_cycles": 2}'],
     "agent names must not change"),
    (["--env-kwargs", "[1, 2]"], "JSON object"),
    (["--num-envs", "0"], "num_envs=0 is invalid"),
    (["--schedule", "nonsense"], "unknown schedule"),
])
def test_cli_bad_input_is_one_error_line_and_exit_2(argv, message, capsys, tmp_path):
    rc = ppobr_main(["train-marl", *argv, "--total-timesteps", "64", "--num-envs", "2",
                     "--num-steps", "16", "--no-progress", "--run-dir", str(tmp_path / "r")]
                    if "--num-envs" not in argv else
                    ["train-marl", *argv, "--total-timesteps", "64", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error:") and message in err, err


def test_resume_without_run_dir_is_refused(capsys):
    assert ppobr_main(["train-marl", "--resume"]) == 2
    assert "--resume needs --run-dir" in capsys.readouterr().err


def test_config_rejects_bad_fields():
    from ppobr.marl.config import MARLConfig

    with pytest.raises(ValueError, match="gamma=1.5 is invalid"):
        MARLConfig(gamma=1.5)
    with pytest.raises(ValueError, match="num_minibatches"):
        MARLConfig(num_envs=1, num_steps=2, num_minibatches=4)
    cfg = MARLConfig(env_kwargs=json.dumps({"N": 3}))
    assert cfg.env_kwargs_dict() == {"N": 3}


# ---- env names that follow their packages ------------------------------------------------
def _fake_env_package(root, name, versions):
    """A package whose modules ``game_vN`` each re-export the toy env (a stand-in for mpe2)."""
    pkg = root / name
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    for v in versions:
        (pkg / f"game_v{v}.py").write_text("from ppobr.marl.toy import parallel_env  # noqa: F401\n")
    return pkg


def test_an_unversioned_name_resolves_to_the_newest_installed_version(tmp_path, monkeypatch):
    from ppobr.marl.envs import env_versions, resolve_env_path

    _fake_env_package(tmp_path, "fakezoo", [1, 3, 10])
    monkeypatch.syspath_prepend(str(tmp_path))
    assert env_versions("fakezoo", "game") == ["game_v1", "game_v3", "game_v10"]  # numeric order
    assert resolve_env_path("fakezoo.game") == "fakezoo.game_v10"
    assert resolve_env_path("fakezoo.game:parallel_env") == "fakezoo.game_v10:parallel_env"
    assert resolve_env_path("fakezoo.game_v3") == "fakezoo.game_v3"  # a versioned name is used as given
    assert resolve_env_path("ppobr.marl.toy") == "ppobr.marl.toy"  # no versioned siblings
    with pytest.raises(ValueError, match=r"fakezoo.game_v2 is not installed: fakezoo has game_v1, game_v3, game_v10"):
        resolve_env_path("fakezoo.game_v2")


def test_real_packages_resolve_to_envs_that_exist():
    from ppobr.marl.envs import resolve_env_path

    for name in ("mpe2.simple_spread", "pettingzoo.sisl.multiwalker",
                 "pettingzoo.butterfly.knights_archers_zombies"):
        resolved = resolve_env_path(name)
        assert resolved.startswith(name + "_v"), resolved
        describe_env(load_env_factory(resolved)())


def test_cli_records_the_resolved_version_and_refuses_a_missing_one(tmp_path, capsys):
    from ppobr.marl.envs import env_versions

    newest = env_versions("mpe2", "simple_spread")[-1]
    rc = ppobr_main(["train-marl", "--env", "mpe2.simple_spread", "--total-timesteps", "1000",
                     "--no-progress", "--run-dir", str(tmp_path / "R")])
    assert rc == 0
    assert json.loads((tmp_path / "R" / "config.json").read_text())["env"] == f"mpe2.{newest}"
    capsys.readouterr()
    rc = ppobr_main(["train-marl", "--env", "mpe2.simple_spread_v1", "--total-timesteps", "1000",
                     "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("error:")
    assert f"mpe2 has {newest}" in err or newest in err, err


def test_resume_keeps_the_version_a_run_started_with(tmp_path, monkeypatch):
    from ppobr.marl.config import MARLConfig
    from ppobr.marl.trainer import MARLTrainer

    _fake_env_package(tmp_path, "fakezoo2", [1])
    monkeypatch.syspath_prepend(str(tmp_path))
    kw = dict(env="fakezoo2.game", num_envs=2, num_steps=16, num_minibatches=2, update_epochs=1,
              total_timesteps=128, checkpoint_every=1, run_dir=str(tmp_path / "run"),
              progress=False, tensorboard=False)
    tr = MARLTrainer(MARLConfig(**kw))
    tr.train(max_iterations=2)
    tr.close()
    _fake_env_package(tmp_path, "fakezoo2", [2])  # a newer version gets installed meanwhile
    for mod in [m for m in sys.modules if m.startswith("fakezoo2")]:
        del sys.modules[mod]
    tr = MARLTrainer(MARLConfig(**{**kw, "resume": True}))
    assert tr.cfg.env == "fakezoo2.game_v1"
    tr.close()
    fresh = MARLTrainer(MARLConfig(**{**kw, "run_dir": str(tmp_path / "other")}))
    assert fresh.cfg.env == "fakezoo2.game_v2"
    fresh.close()
