"""Which TRL carries what: GRPO on any supported TRL; PPOBRTrainer on TRL 1.12.x (over TRL's PPOTrainer)
and beyond it (on transformers + accelerate); TRL's own PPO only on 1.12.x, with one clear error otherwise."""

from __future__ import annotations

import subprocess
import sys

import pytest

trl = pytest.importorskip("trl")

from ppobr_trl import _compat  # noqa: E402

try:
    import trl.experimental.ppo  # noqa: F401

    HAS_PPO = True
except ImportError:
    HAS_PPO = False


def test_trl_without_ppo_names_the_version_to_install(monkeypatch):
    # A None entry in sys.modules makes `import trl.experimental.ppo` fail, as on TRL >= 1.13.
    monkeypatch.setitem(sys.modules, "trl.experimental.ppo", None)
    with pytest.raises(ImportError) as info:
        _compat.load_ppo()
    msg = str(info.value)
    assert "has no PPOTrainer" in msg and "1.12" in msg and "1.13" in msg and "pip install" in msg
    assert "\n" not in msg and info.value.__cause__ is None  # one line, no chained traceback


def test_missing_trl_is_reported(monkeypatch):
    monkeypatch.setitem(sys.modules, "trl", None)
    with pytest.raises(ImportError, match="TRL is not installed"):
        _compat.load_ppo()


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_grpo_never_loads_trls_ppo():
    res = _python("import sys, ppobr_trl; from ppobr_trl import GRPOBRTrainer, RewardFunctionModel; "
                  "print('trl.experimental.ppo' in sys.modules)")
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "False"


def test_ppobr_trainer_works_on_a_trl_without_ppo():
    """As on TRL >= 1.13 (simulated on any line: TRL's PPO module made unimportable), PPOBRTrainer
    is the standalone one, with PPOBRConfig, and nothing of TRL's PPO is loaded."""
    res = _python("import sys; sys.modules['trl.experimental.ppo'] = None\n"
                  "from ppobr_trl import PPOBRConfig, PPOBRTrainer, StandalonePPOBRTrainer\n"
                  "import ppobr_trl.ppo as m\n"
                  "print(PPOBRTrainer is StandalonePPOBRTrainer, m.TRL_PPO, m.CONFIGS == (PPOBRConfig,))")
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["True", "None", "True"]


@pytest.mark.skipif(not HAS_PPO, reason=f"TRL {trl.__version__} has no PPOTrainer (removed in 1.13)")
def test_on_trl_1_12_ppobr_trainer_subclasses_trls():
    import ppobr_trl
    from ppobr_trl import ppo

    assert issubclass(ppobr_trl.PPOBRTrainer, trl.experimental.ppo.PPOTrainer)
    assert issubclass(ppobr_trl.PPOBRTrainer, ppo.PPOBRLoop) and issubclass(ppo.StandalonePPOBRTrainer, ppo.PPOBRLoop)


@pytest.mark.skipif(not HAS_PPO, reason=f"TRL {trl.__version__} has no PPOTrainer (removed in 1.13)")
def test_installed_trl_carries_ppo():
    trainer, config = _compat.load_ppo()
    assert trainer.__name__ == "PPOTrainer" and config.__name__ == "PPOConfig"
