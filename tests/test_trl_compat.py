"""A TRL without PPO gets a message that names the versions which carry it."""

from __future__ import annotations

import sys

import pytest

pytest.importorskip("trl")

from ppobr_trl import _compat  # noqa: E402


def test_trl_without_ppo_names_the_versions_that_carry_it(monkeypatch):
    # A None entry in sys.modules makes `import trl.experimental.ppo` fail, as on TRL >= 1.13.
    monkeypatch.setitem(sys.modules, "trl.experimental.ppo", None)
    with pytest.raises(ImportError) as info:
        _compat.load_ppo()
    msg = str(info.value)
    assert "has no PPOTrainer" in msg and "1.12" in msg and "1.13" in msg and "pip install" in msg


def test_missing_trl_is_reported(monkeypatch):
    monkeypatch.setitem(sys.modules, "trl", None)
    with pytest.raises(ImportError, match="TRL is not installed"):
        _compat.load_ppo()


def test_installed_trl_carries_ppo():
    trainer, config = _compat.load_ppo()
    assert trainer.__name__ == "PPOTrainer" and config.__name__ == "PPOConfig"
