"""The one output format of the standalone benchmark scripts (speed, throughput, overhead, the
device check): a *record*, written only where the command was told to write (``--out PATH``).

A record is ``PATH.json``::

    {"benchmark": "speed", "command": ["python", "-m", "benchmarks.speed", ...],
     "machine": {...}, "rows": [{...}, ...], "commit": "...", "load": 1.9, ...}

``machine`` is :func:`ppobr.experiments.results.machine_info` (platform, CPU model, cores,
memory, Python and torch), the same the suites' ``suite.json`` records; ``commit`` the code's
commit, ``load`` the 1-minute load average when the record was made (these machines are
shared); ``rows`` are flat measurements, one dict each; a script
may add keys of its own beside them (never in place of them). Beside it, ``PATH.md`` holds the
Markdown table the script printed. Without ``--out`` a script prints its table and writes
nothing, so running it leaves a checkout clean.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["add_out_argument", "make_record", "write_record", "read_record", "paths"]

KEYS = ("benchmark", "command", "machine", "rows")
"""What every record holds (``commit`` and ``load`` too, from :func:`make_record`)."""


def add_out_argument(p: argparse.ArgumentParser, default: str | None = None) -> None:
    """The ``--out PATH`` flag every script takes (PATH.json and PATH.md; a suffix is dropped)."""
    p.add_argument("--out", default=default, metavar="PATH",
                   help="write the record to PATH.json and the table to PATH.md (without it, print only)")


def paths(out: str | Path) -> tuple[Path, Path]:
    """``(PATH.json, PATH.md)`` for ``--out PATH`` (``PATH.json`` or ``PATH.md`` name the same)."""
    out = Path(out)
    if out.suffix in (".json", ".md"):
        out = out.with_suffix("")
    return out.with_name(out.name + ".json"), out.with_name(out.name + ".md")


def make_record(benchmark: str, rows: Sequence[dict[str, Any]], *, command: Sequence[str] | None = None,
                machine: dict[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    """A record of ``rows`` (each a dict of plain values) measured by ``benchmark`` now, here."""
    if not benchmark:
        raise ValueError("a record needs the benchmark's name")
    bad = [i for i, r in enumerate(rows) if not isinstance(r, dict)]
    if bad:
        raise ValueError(f"{benchmark}: rows must be dicts; row {bad[0]} is {type(rows[bad[0]]).__name__}")
    clash = sorted(set(extra) & {*KEYS, "commit", "load"})
    if clash:
        raise ValueError(f"{benchmark}: extra keys may not replace {clash}")
    if machine is None:
        from ppobr.experiments.results import machine_info

        machine = machine_info()
    argv = list(command) if command is not None else [Path(sys.executable).name, *_module_argv()]
    from ppobr.experiments.results import git_commit

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"benchmark": benchmark, "command": argv, "machine": machine, "rows": [dict(r) for r in rows],
            "commit": git_commit(), "load": load, **extra}


def _module_argv() -> list[str]:
    """``-m benchmarks.X args...`` when run as a module, else the script's argv."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is not None and spec.name:
        return ["-m", spec.name.removesuffix(".__main__"), *sys.argv[1:]]
    return list(sys.argv)


def write_record(out: str | Path, record: dict[str, Any], table: str) -> tuple[Path, Path]:
    """Write ``record`` to ``PATH.json`` and ``table`` to ``PATH.md``; the paths written."""
    missing = [k for k in KEYS if k not in record]
    if missing:
        raise ValueError(f"not a record: missing {missing} (build it with make_record)")
    js, md = paths(out)
    js.parent.mkdir(parents=True, exist_ok=True)
    js.write_text(json.dumps(record, indent=1, default=float) + "\n")
    md.write_text(table if table.endswith("\n") else table + "\n")
    return js, md


def read_record(path: str | Path) -> dict[str, Any]:
    """A record written by :func:`write_record` (``ValueError`` naming the file if it is not one)."""
    path = Path(path)
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or any(k not in data for k in KEYS) or not isinstance(data["rows"], list):
        raise ValueError(f"{path} is not a benchmark record (it needs {', '.join(KEYS)}); files written "
                         "before benchmarks/records.py keep their own formats (benchmarks/README.md)")
    return data
