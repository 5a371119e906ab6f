"""The fields both trainers share are declared once (``ppobr.config.TrainConfig``); a trainer
states only its own defaults and help, as data, and its presets' values reach the help text."""

from __future__ import annotations

import dataclasses

import pytest

from ppobr.config import TrainConfig
from ppobr.marl.config import MARLConfig
from ppobr.ppo.config import PPOConfig
from ppobr.presets import MARL_PRESETS, PRESETS

SHARED = {f.name for f in dataclasses.fields(TrainConfig)}


def _defaults(cls: type) -> dict:
    return {f.name: f.default for f in dataclasses.fields(cls) if f.name in SHARED}


def test_each_trainer_keeps_its_own_defaults():
    base = _defaults(TrainConfig)
    ppo, marl = _defaults(PPOConfig), _defaults(MARLConfig)
    assert {k: v for k, v in ppo.items() if base[k] != v} == {"env": "CartPole-v1", "clip_coef": None,
                                                                "clip_vloss": None}
    assert {k: v for k, v in marl.items() if base[k] != v} == {"env": "mpe2.simple_spread",
                                                                 "total_timesteps": 200_000}
    # the shared fields keep TrainConfig's order in both
    order = [f.name for f in dataclasses.fields(TrainConfig)]
    for cls in (PPOConfig, MARLConfig):
        assert [f.name for f in dataclasses.fields(cls) if f.name in SHARED] == order


def test_a_second_declaration_is_refused():
    with pytest.raises(TypeError, match=r"declares \['gamma'\] again"):
        @dataclasses.dataclass
        class Again(TrainConfig):
            gamma: float | None = 0.9

    with pytest.raises(TypeError, match="not TrainConfig fields"):
        @dataclasses.dataclass
        class Unknown(TrainConfig):
            field_defaults = {"gama": 0.9}


def _help(cls: type, prog: str) -> str:
    import contextlib
    import io

    from ppobr.config import cli_config

    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        cli_config(cls, ["--help"], prog=prog)
    return " ".join(out.getvalue().split())


def test_the_help_quotes_the_preset_table(monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")
    text = _help(PPOConfig, "ppobr train")
    lrs = {repr(row["learning_rate"]) for row in PRESETS.values()}
    assert all(lr in text.split("--learning-rate", 1)[1].split("--", 1)[0] for lr in lrs)
    assert "Gymnasium env id" in text and "(default: CartPole-v1)" in text
    text = _help(MARLConfig, "ppobr train-marl")
    assert f"the preset's, {MARL_PRESETS['default']['learning_rate']!r}" in text
    assert "Import path of a module with parallel_env" in text and "(default: 200000)" in text
