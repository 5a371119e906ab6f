"""The benchmark suite's runner is the package's: ``ppobr.experiments.runner`` fans the runs out
(local processes, populations, Ray, resume by skipping finished runs) and
``ppobr.experiments.results`` keeps the results directory (layout, summaries, parked runs,
suite.json). ``ppobr compare`` runs through the same code. This module only names them for the
suite's callers (``python -m benchmarks``, the report, the tests); it defines nothing.
"""

from __future__ import annotations

from ppobr.experiments.parked import ParkedRunError, park, parked_path
from ppobr.experiments.results import (
    ResultsMismatchError,
    check_manifest,
    config_path,
    cpu_model,
    git_commit,
    keep_config,
    machine_info,
    reward_term_stats,
    run_dir_of,
    siblings,
    summarize_run,
    summary_path,
)
from ppobr.experiments.runner import execute_group, group_specs, population_key, population_main, run_specs

# the names the suite's tests have always used
_check_manifest = check_manifest
_execute_group = execute_group

__all__ = ["run_specs", "summarize_run", "summary_path", "config_path", "keep_config", "machine_info",
           "park", "parked_path", "ResultsMismatchError", "ParkedRunError", "cpu_model", "git_commit",
           "group_specs", "population_key", "population_main", "reward_term_stats", "run_dir_of",
           "siblings", "execute_group"]
