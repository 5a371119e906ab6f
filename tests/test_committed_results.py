"""The committed benchmark results regenerate from their run summaries alone.

Every ``benchmarks/results/*`` directory with a ``suite.json`` holds the summaries of its runs and
the report built from them, each row linking to the summaries it came from; the results table of
benchmarks/results/small-scale.md is the output of ``benchmarks summary`` over the small-scale
directories, the README's Results section and docs/results.md are short doorways whose
paper-scale rows are the paper-mujoco report's; the per-method final-return tables of the pages
beside the results (benchmarks/results/*.md) are the summaries' numbers as the report formats
them. If a report or a page drifts from the summaries (edited by hand, or left behind by a change
to the analysis), these fail.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from benchmarks.report import build_report, summary_table

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
SUITE_DIRS = sorted(p.parent.relative_to(RESULTS).as_posix()
                    for p in [*RESULTS.glob("*/suite.json"), *RESULTS.glob("generic/*/suite.json")])
SMALL_DIRS = ["small-control", "small-mujoco", "small-humanoid", "small-marl", "small-lm"]


def test_the_generic_evidence_page_is_generated_output():
    from benchmarks.generic_report import main

    assert main(["--check"]) == 0, "benchmarks/results/generic/README.md: run python -m benchmarks.generic_report"


def test_the_small_results_are_committed():
    assert set(SMALL_DIRS) <= set(SUITE_DIRS)


@pytest.mark.parametrize("name", SUITE_DIRS)
def test_committed_report_regenerates_from_its_summaries(tmp_path, name):
    src = RESULTS / name
    dst = tmp_path / name
    dst.mkdir(parents=True)
    shutil.copy(src / "suite.json", dst / "suite.json")
    shutil.copytree(src / "summaries", dst / "summaries")
    for sibling in json.loads((src / "suite.json").read_text()).get("read_with", []):  # read with it
        shutil.copytree(RESULTS / sibling / "summaries", tmp_path / sibling / "summaries")
        shutil.copy(RESULTS / sibling / "suite.json", tmp_path / sibling / "suite.json")
        if (RESULTS / sibling / "retests.json").is_file():  # its re-tests' held-out runs stay out
            shutil.copy(RESULTS / sibling / "retests.json", tmp_path / sibling / "retests.json")
    for extra in ("retests.json", "configs", "parked"):  # a re-test's registration; the runs' configs; runs in flight
        if (src / extra).is_file():
            shutil.copy(src / extra, dst / extra)
        elif (src / extra).is_dir():
            shutil.copytree(src / extra, dst / extra)
    report = build_report(dst)
    assert report.read_text() == (src / "report.md").read_text(), (
        f"benchmarks/results/{name}/report.md differs from what its summaries give; "
        f"regenerate it with `python -m benchmarks report benchmarks/results/{name}`")
    made = sorted(p.name for p in (dst / "figures").glob("*.png"))
    assert made == sorted(p.name for p in (src / "figures").glob("*.png"))


@pytest.mark.parametrize("name", SUITE_DIRS)
def test_every_report_row_links_to_the_summaries_it_came_from(name):
    import re

    report = RESULTS / name / "report.md"
    text = report.read_text()
    ids = set(re.findall(r'<a id="([^"]+)"></a>', text))
    ids |= {re.sub(r"[^\w\- ]", "", ln.lstrip("#").strip().lower()).replace(" ", "-")  # GitHub's heading ids
            for ln in text.splitlines() if ln.startswith("#")}
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links
    for link in links:
        if link.startswith("#"):
            assert link[1:] in ids, f"{report}: no anchor for {link}"
        else:
            assert (report.parent / link).is_file(), f"{report}: {link} does not exist"
    above = text.split("## Runs behind the rows")[0].splitlines()
    # a table's data rows: a row that is not a header (the line after a header is its |---| rule)
    bare = [ln for ln, after in zip(above, above[1:] + [""])
            if ln.startswith("| ") and not after.startswith("|---") and "](" not in ln]
    assert not bare, f"{report}: rows without a link to their runs: {bare[:3]}"
    # each (task, method) row of the runs section lists its runs' summaries, one link per run
    listed = re.findall(r"\]\(((?:\.\./[^/]+/)?summaries/[^)]+)\)", text.split("## Runs behind the rows")[1])
    assert len(listed) == len(set(listed)) >= len(list((RESULTS / name / "summaries").glob("*.json")))


def _summary() -> str:
    return summary_table([RESULTS / d for d in SMALL_DIRS], links_from=RESULTS)


SUMMARY_COMMAND = ("`python -m benchmarks summary " + " ".join(f"benchmarks/results/{d}" for d in SMALL_DIRS)
                   + " --links-from benchmarks/results`")
PAGES = sorted(RESULTS.glob("*.md"))
"""The pages beside the results directories: the tables and lab notes that docs/ links to."""


def test_results_table_is_the_summary_of_the_committed_runs():
    results = (RESULTS / "small-scale.md").read_text()
    assert _summary().strip() in results, f"benchmarks/results/small-scale.md's table differs from {SUMMARY_COMMAND}"


def _readme_results() -> list[str]:
    lines = (ROOT / "README.md").read_text().splitlines()
    start = lines.index("## Results")
    end = next(i for i in range(start + 1, len(lines)) if lines[i].startswith("## "))
    return lines[start:end]


def test_readme_results_is_a_short_doorway_to_the_docs():
    # the README summarises (at most 40 lines) and links; the tables live beside the results
    section = _readme_results()
    while section and not section[-1].strip():
        section.pop()
    assert len(section) <= 40, f"README's Results section is {len(section)} lines; keep it to 40"
    assert "(docs/results.md)" in "\n".join(section)
    assert "(benchmarks/results/README.md)" in "\n".join(section)
    # the small-scale pooled table the README used to carry is in the docs, as summary prints it
    table = _summary()
    start = table.index("Pooled over the 6 gym tasks")
    first = table.index("| method |", start)
    end = table.find("\n\n", first)
    pooled = table[first:end if end >= 0 else len(table)].strip()
    assert pooled.count("\n") >= 3 and "| kl-ppo |" in pooled, pooled  # not an empty slice
    assert pooled in (RESULTS / "small-scale.md").read_text()


def test_docs_keep_the_how_tos_and_the_record_sits_beside_the_reports():
    # docs/results.md is a doorway: one headline table and links; no page of docs/ is the record
    doc = (ROOT / "docs" / "results.md").read_text()
    assert len(doc.splitlines()) <= 40 and "(../benchmarks/results/README.md)" in doc
    index = (RESULTS / "README.md").read_text()
    for page in PAGES:
        if page.name not in ("README.md", "VERDICT_CHANGES.md"):
            assert f"({page.name}" in index, f"benchmarks/results/README.md does not index {page.name}"


def _doc_table(header_start: str) -> list[list[str]]:
    """The cells of the table (in the pages beside the results) whose header starts with ``header_start``."""
    found = [page for page in PAGES if any(ln.startswith(header_start) for ln in page.read_text().splitlines())]
    assert len(found) == 1, f"{header_start!r} heads a table in {found or 'no page'}; expected one"
    lines = found[0].read_text().splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith(header_start))
    rows = []
    for ln in lines[first:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip("|").split("|")])
    return [rows[0]] + rows[2:]  # without the |---| rule


def _final_returns(dirs: list[str]) -> dict[tuple[str, str], tuple[int, str]]:
    """(task, method) -> (seeds, "mean ± std" of the final return as the report formats it)."""
    from collections import defaultdict

    from benchmarks.report import TaskStats, _digits, _fmt, load_summaries

    out = {}
    for d in dirs:
        by_task = defaultdict(list)
        for r in load_summaries(RESULTS / d)[1]:
            by_task[r["task"]].append(r)
        for task, runs in by_task.items():
            ts = TaskStats(task, runs)
            dg = _digits(ts.r_low, ts.r_ref)
            for m in ts.by_method:
                row = ts.method_row(m)
                # the docs print a typographic minus
                cell = f"{_fmt(row['final_mean'], dg)} ± {_fmt(row['final_std'], dg)}".replace("-", "−")
                out[task, m] = (row["n"], cell)
    return out


CONTROL_ROWS = {"PPO (constant 0.2)": "ppo", "PPO, constant 0.276 (control)": "ppo-wide",
                "PPO-BR, plateau": "ppobr-plateau", "PPO-BR, progress (Eq. 6 literally)": "ppobr-progress",
                "entropy-only": "entropy-only", "reward-only": "reward-only", "annealed epsilon": "anneal",
                "KL-PPO": "kl-ppo"}
MARL_ROWS = {"IPPO, constant ε": "ippo", "IPPO + PPO-BR, shared": "ippo-ppobr-shared",
             "IPPO + PPO-BR, per agent": "ippo-ppobr-per-agent", "MAPPO, constant ε": "mappo",
             "MAPPO + PPO-BR, shared": "mappo-ppobr-shared", "MAPPO + PPO-BR, per agent": "mappo-ppobr-per-agent"}


def test_results_control_table_is_the_committed_runs():
    finals = _final_returns(["small-control", "small-mujoco", "small-humanoid"])
    pooled = {ln.split(" | ")[0].strip("| "): ln.split(" | ") for ln in _summary().splitlines()
              if ln.startswith("| ") and " | 6 | " in ln}
    header, *rows = _doc_table("| method | seeds | CartPole-v1")
    tasks = [h.split(",")[0] for h in header[2:8]]
    assert [r[0] for r in rows] == list(CONTROL_ROWS)
    for label, seeds, *cells in rows:
        m = CONTROL_ROWS[label]
        for task, cell in zip(tasks, cells[:6]):
            assert (int(seeds), cell) == finals[task, m], (label, task)
        iqm, wilcoxon = cells[6], cells[7]
        assert iqm == pooled[m][3], label
        want = pooled[m][5].strip(" |").replace("p=", "p = ").replace("p<", "p < ").replace("(n=", "(")
        assert wilcoxon == want, label


def test_results_marl_table_is_the_committed_runs():
    finals = _final_returns(["small-marl"])
    header, *rows = _doc_table("| method | simple_spread | multiwalker |")
    assert [r[0] for r in rows] == list(MARL_ROWS)
    for label, *cells in rows:
        for task, cell in zip(header[1:], cells):
            assert cell == finals[task, MARL_ROWS[label]][1], (label, task)


def test_results_learning_table_is_the_committed_runs():
    finals = _final_returns(["learning"])
    header, *rows = _doc_table("| env | steps | ppobr PPO (constant 0.2)")
    assert [r[0] for r in rows] == ["CartPole-v1", "Hopper-v5"]
    for task, _steps, ppo, ppobr, _cleanrl in rows:  # CleanRL's column is CleanRL's published runs
        assert ppo.split(" (")[0] == finals[task, "ppo"][1], task
        assert ppobr.split(" (")[0] == finals[task, "ppobr-plateau"][1], task


@pytest.mark.parametrize("doc", ["README.md", "docs/results.md"])
def test_doorway_paper_scale_rows_are_the_paper_mujoco_report_rows(doc):
    # the report's rows without their last cell, the link to the runs (which is the report's own)
    report = [ln.rsplit(" | ", 1)[0] + " |" for ln in (RESULTS / "paper-mujoco" / "report.md").read_text().splitlines()
              if ln.startswith("| ") and "](#runs-" in ln.rsplit(" | ", 1)[-1]]
    claims = ("| higher final return", "| 29.1% faster", "| 2.3x lower", "| < 2% runtime")
    lines = _readme_results() if doc == "README.md" else (ROOT / doc).read_text().splitlines()
    quoted = [ln for ln in lines if ln.startswith(claims) and " vs " in ln.split(" | ")[1]]
    assert len(quoted) == 4, f"{doc}'s paper-scale table should quote one row per claim"
    for ln in quoted:
        assert ln in report, f"{doc} row not in benchmarks/results/paper-mujoco/report.md: {ln}"


def test_results_paper_scale_table_is_the_committed_runs():
    # one row per (task, method) committed in paper-mujoco, none missing, none left behind
    finals = _final_returns(["paper-mujoco"])
    header, *rows = _doc_table("| task | method | seeds | final return (mean ± std) | raw final-phase std |")
    shown = {(task, label.split(" ")[0]): (int(seeds), cell) for task, label, seeds, cell, *_ in rows}
    assert len(shown) == len(rows), "a (task, method) appears twice in the paper-scale table"
    assert shown == finals


def test_trust_region_headline_rows_are_the_paper_mujoco_rules_report_rows():
    report = [ln.rsplit(" | ", 1)[0] + " |" for ln in
              (RESULTS / "paper-mujoco-rules" / "report.md").read_text().splitlines()
              if ln.startswith("| ") and "](#runs-" in ln.rsplit(" | ", 1)[-1]]
    rules = ("| ppobr-plateau | 4 |", "| kl-target | 4 |", "| clip-higher | 4 |", "| dual-clip | 4 |")
    quoted = [ln for ln in (ROOT / "docs" / "trust-region.md").read_text().splitlines() if ln.startswith(rules)]
    assert len(quoted) == 4
    for ln in quoted:
        assert ln in report, f"docs/trust-region.md row not in benchmarks/results/paper-mujoco-rules/report.md: {ln}"
