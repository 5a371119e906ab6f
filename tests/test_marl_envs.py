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
    ("mpe2.simple_spread_v3", {}),
    ("pettingzoo.sisl.multiwalker_v9", {}),
    ("pettingzoo.butterfly.knights_archers_zombies_v11", {"max_cycles": 100}),
    ("ppobr.marl.toy", {"n_actions": [2, 5, 3], "obs_dims": [4, 5, 3], "die_at": {"agent_1": 3}}),
]


@pytest.mark.parametrize("path,kwargs", ENVS, ids=[p for p, _ in ENVS])
def test_envs_pass_parallel_api_test(path, kwargs):
    check_parallel_api(load_env_factory(path, kwargs), num_cycles=120)


def test_describe_env_reads_spaces_and_state():
    spread = describe_env(load_env_factory("mpe2.simple_spread_v3")())
    assert spread.agents == ("agent_0", "agent_1", "agent_2")
    assert spread.obs_dims == (18, 18, 18) and spread.discrete and spread.action_dims == (5, 5, 5)
    assert spread.state_dim == 54
    walker = describe_env(load_env_factory("pettingzoo.sisl.multiwalker_v9")())
    assert not walker.discrete and walker.action_dims == (4, 4, 4)
    assert walker.action_low[0] == (-1.0,) * 4
    kaz = describe_env(load_env_factory("pettingzoo.butterfly.knights_archers_zombies_v11")())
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
    make = load_env_factory("mpe2.simple_spread_v3:env")  # the AEC constructor
    with pytest.raises(ValueError, match="AEC env"):
        make()


def test_unsupported_spaces_are_refused():
    with pytest.raises(ValueError, match="only Box observations"):
        describe_env(load_env_factory("ppobr.marl.toy", {"dict_obs": True})())


def test_bad_env_kwargs_are_refused():
    with pytest.raises(ValueError, match="fix --env-kwargs"):
        load_env_factory("mpe2.simple_spread_v3", {"no_such_kwarg": 1})()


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
    (["--env", "mpe2.simple_spread_v3:env"], "AEC env"),
    (["--env", "ppobr.marl.toy", "--env-kwargs", '{"dict_obs": true}'], "only Box observations"),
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
