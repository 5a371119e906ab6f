"""The report's input: a results directory's manifest and run summaries (with the runs of the
siblings it is read with), its pre-registered re-tests, and the suites' order of methods."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from benchmarks.runner import siblings
from benchmarks.suites import METHODS


def _ordered(methods) -> list[str]:
    """Methods in the suites' declaration order; names the suites do not declare go last."""
    known = [m for m in METHODS if m in methods]
    return known + sorted(m for m in set(methods) if m not in METHODS)


def _baseline(method: str) -> str | None:
    """The method's own baseline (the first it is compared against), if the suites declare one."""
    m = METHODS.get(method)
    return m.versus[0] if m and m.versus else None


def load_summaries(results: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    results = Path(results)
    manifest_path = results / "suite.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{results} is not a benchmark results directory (no suite.json)")
    manifest = json.loads(manifest_path.read_text())
    rows = [json.loads(p.read_text()) for p in sorted((results / "summaries").glob("*.json"))]
    if not rows:
        raise ValueError(f"{results} has no run summaries yet; run `python -m benchmarks run` first")
    # a sibling directory of the same suite and scale whose runs this one is read together with
    # (suite.json's "read_with", names relative to this directory's parent)
    seen = {(r["task"], r["method"], r["seed"]) for r in rows}
    for name, other in zip(manifest.get("read_with", []),
                           siblings(results, manifest.get("read_with", []), manifest.get("suite"),
                                    manifest.get("scale"))):
        for p in sorted((other / "summaries").glob("*.json")):
            row = json.loads(p.read_text())
            key = (row["task"], row["method"], row["seed"])
            if key in seen:
                raise ValueError(f"{key[0]} / {key[1]} seed {key[2]} is in both {results} and {other}; "
                                 "a run belongs to one results directory")
            seen.add(key)
            row["read_from"] = name  # ran elsewhere: its steps/s are another machine's and load's
            rows.append(row)
    return manifest, rows


def load_retests(results: str | Path) -> list[dict[str, Any]]:
    """The pre-registered re-tests of a results directory (``retests.json``; none if absent)."""
    p = Path(results) / "retests.json"
    return json.loads(p.read_text())["tests"] if p.is_file() else []


def _held_out(row: dict[str, Any], retests: list[dict[str, Any]]) -> bool:
    return any(row["task"] == rt["task"] and row["method"] in (rt["method"], rt["versus"])
               and row["seed"] in rt["seeds"] for rt in retests)
