"""``ppobr check-env``: what the trainer builds for an env, for both APIs, or one line and exit 2."""

from __future__ import annotations

import json

import pytest

from ppobr.cli import main


def _run(capsys, *argv):
    rc = main(["check-env", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_a_gymnasium_env_shows_its_spaces_network_and_update_path(capsys):
    rc, out, _ = _run(capsys, "CartPole-v1")
    assert rc == 0
    assert "preset: classic" in out and "Discrete(2) -> categorical" in out
    assert "network: MLPActorCritic; update path: fast" in out
    assert "gymnasium check_env: passed" in out and "\x1b[" not in out


def test_the_family_the_trainer_picks_and_its_preset_row_are_shown(capsys):
    """Pendulum is a classic env whose Box actions take the mujoco row: both are printed, and
    --json gives them as one object."""
    rc, out, _ = _run(capsys, "Pendulum-v1", "--no-api-test")
    assert rc == 0 and "family: classic; preset: mujoco" in out.splitlines()
    rc, out, _ = _run(capsys, "CartPole-v1", "--no-api-test", "--json")
    assert rc == 0 and json.loads(out)["family"] == {"name": "classic", "preset": "classic"}


def test_a_multi_agent_env_shows_its_marl_family(capsys):
    """The MARL side's pick (ppobr.marl.families): mpe for mpe2, default for any other module."""
    pytest.importorskip("mpe2")
    rc, out, _ = _run(capsys, "mpe2:simple_spread", "--env-kwargs", '{"N": 2, "max_cycles": 5}', "--json")
    got = json.loads(out)  # one JSON object: the API test's own "Passed" line stays off stdout
    assert rc == 0 and got["multi_agent"] and got["family"] == {"name": "mpe", "preset": "mpe"}
    assert any(line.startswith("family: mpe; preset: mpe; algo ippo") for line in got["lines"])
    rc, out, _ = _run(capsys, "ppobr.marl.toy", "--no-api-test")
    assert rc == 0 and "family: default; preset: default; algo ippo" in out


def test_a_dict_env_shows_one_encoder_per_key(capsys):
    pytest.importorskip("minigrid")
    rc, out, _ = _run(capsys, "minigrid:MiniGrid-Empty-5x5-v0", "--obs-keys", "image,direction", "--json")
    lines = json.loads(out)["lines"]
    assert rc == 0
    assert "observation: image: Box(0, 255, (7, 7, 3), uint8) -> CNN" in lines
    assert "observation: direction: Discrete(4) -> one-hot" in lines
    assert any(line.startswith("network: SpacesActorCritic; update path: autograd") for line in lines)


def test_a_text_key_is_one_line_naming_obs_keys(capsys):
    pytest.importorskip("minigrid")
    rc, out, err = _run(capsys, "minigrid:MiniGrid-Empty-5x5-v0")
    assert rc == 2 and out == ""
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert "mission" in err and "--obs-keys" in err


def test_a_pettingzoo_env_is_detected_and_api_tested(capsys):
    pytest.importorskip("mpe2")
    rc, out, _ = _run(capsys, "mpe2.simple_spread", "--env-kwargs", '{"N": 2, "max_cycles": 5}')
    assert rc == 0
    assert "a PettingZoo Parallel env" in out and "agents (2)" in out
    assert "pettingzoo parallel_api_test: passed" in out


def test_a_package_colon_env_pettingzoo_name_is_multi_agent():
    pytest.importorskip("mpe2")
    from ppobr.checkenv import is_multi_agent

    assert is_multi_agent("mpe2:simple_spread") and is_multi_agent("mpe2.simple_spread")
    assert not is_multi_agent("CartPole-v1") and not is_multi_agent("popgym:popgym-RepeatPreviousEasy-v0")


def test_an_unknown_env_is_one_line(capsys):
    rc, _, err = _run(capsys, "NoSuchEnv-v9")
    assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1
