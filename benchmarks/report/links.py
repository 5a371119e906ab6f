"""Where each row of a report comes from: every table row ends in a link to an anchor of the
report's last section, *Runs behind the rows*, which lists, per task and method, the summary
file of each run (``summaries/<task>__<method>__seed<k>.json``, or a sibling directory's for runs
read with it), relative to the report, so the links work in a checkout and on GitHub alike."""

from __future__ import annotations

import re
from collections import defaultdict
from typing import Any

from benchmarks.report.load import _ordered


def anchor(task: str | None, method: str) -> str:
    """The id of a (task, method) row of the runs section; ``task=None``: the method's first row
    (what a row pooled over tasks links to)."""
    slug = re.sub(r"[^a-z0-9]+", "-", f"{task or ''}--{method}".lower()).strip("-")
    return f"runs-{slug}" if task else f"runs-all-{slug}"


def runs_cell(*keys: tuple[str | None, str]) -> str:
    """A table cell linking to the runs of each (task, method) in ``keys`` (task None: pooled)."""
    return " · ".join(f"[{m}](#{anchor(t, m)})" for t, m in dict.fromkeys(keys))


def summary_link(run: dict[str, Any]) -> str:
    """The run's summary file, relative to its report."""
    stem = f"{run['task']}__{run['method']}__seed{run['seed']}.json"
    return f"../{run['read_from']}/summaries/{stem}" if run.get("read_from") else f"summaries/{stem}"


def runs_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The report's last section: per method (in the suites' order) and task, every run's summary
    (crashed runs and those of pre-registered re-tests included, each marked)."""
    by: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by[r["method"], r["task"]].append(r)
    lines = ["## Runs behind the rows", "",
             "Every table row above links to its runs here: each run's summary, the file its numbers "
             "are computed from (a run read from a sibling directory links there).", "",
             "| method | task | runs (summaries) |", "|---|---|---|"]
    seen: set[str] = set()
    for m in _ordered({m for m, _ in by}):
        for task in sorted(t for mm, t in by if mm == m):
            ids = f'<a id="{anchor(task, m)}"></a>'
            if m not in seen:  # the method's first row is also where a pooled row points
                ids += f'<a id="{anchor(None, m)}"></a>'
                seen.add(m)
            runs = sorted(by[m, task], key=lambda r: (str(r.get("read_from") or ""), r["seed"]))
            cells = ", ".join(f"[seed {r['seed']}]({summary_link(r)})"
                              + ("" if r["status"] == "ok" else " (crashed)") for r in runs)
            lines.append(f"| {ids}{m} | {task} | {cells} |")
    return lines + [""]
