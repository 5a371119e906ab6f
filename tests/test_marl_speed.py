"""benchmarks/marl_speed.py: both trainers get the same settings, and the table comes out."""

import pytest

from benchmarks import marl_speed
from benchmarks.marl_spread import COMMON


def test_ppobr_runs_at_the_shared_settings():
    from ppobr.marl.cli import parse_config

    cfg = parse_config(marl_speed._cli_args("ippo", 2048)).resolved()
    for key in ("num_envs", "num_steps", "update_epochs", "learning_rate", "gamma", "gae_lambda", "ent_coef"):
        assert getattr(cfg, key) == COMMON[key], key
    assert cfg.num_minibatches == marl_speed.NUM_MINIBATCHES and cfg.hidden_size == marl_speed.HIDDEN
    assert cfg.torch_threads == 1 and cfg.tensorboard is False


@pytest.mark.smoke
def test_rows_and_table_from_one_short_repeat():
    rows = marl_speed.rows(repeats=1, iterations=1)
    assert [r["what"] for r in rows] == list(marl_speed.KINDS)
    assert all(r["env_steps"] == 1024 and r["env_steps_per_cpu_s"] > 0 for r in rows)
    ippo = next(r for r in rows if r["what"] == "ppobr-ippo")
    assert ippo["vs_sb3_cpu"] > 0 and ippo["vs_env_cpu"] > 0
    table = marl_speed.markdown(rows)
    assert table.count("\n") == 1 + len(rows) and "ppobr / SB3" in table
