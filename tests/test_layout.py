"""The shape of the tree: the module map in docs/architecture.md names every module, and the
layering holds (arrows point down, the library never imports its benchmarks, small modules,
and a wheel of three packages)."""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIB = ROOT / "ppobr"


def _modules() -> dict[str, Path]:
    out = {}
    for f in sorted(LIB.rglob("*.py")):
        parts = f.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _imports(f: Path, name: str) -> set[str]:
    """Every module of ``ppobr`` that ``f`` imports, at the top or inside a function."""
    mods = _modules()
    pkg = name if f.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            for cand in [base] + [f"{base}.{a.name}" for a in node.names]:
                if cand in mods:
                    found.add(cand)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name in mods}
    return found - {name}


def _related(a: str, b: str) -> bool:
    """A package and its own submodule (``ppobr.ppo`` re-exporting ``ppobr.ppo.trainer``)."""
    return a.startswith(b + ".") or b.startswith(a + ".")


def test_no_two_modules_of_ppobr_import_each_other():
    mods = _modules()
    edges = {n: {d for d in _imports(f, n) if not _related(n, d)} for n, f in mods.items()}

    def reach(a):
        seen, todo = set(), [a]
        while todo:
            for b in edges[todo.pop()]:
                if b not in seen:
                    seen.add(b)
                    todo.append(b)
        return seen

    cycles = sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if a in reach(b)})
    assert not cycles, f"import cycles (inside functions included): {cycles}"


def test_the_library_never_imports_the_benchmarks():
    bad = []
    for f in [*LIB.rglob("*.py"), *(ROOT / "integrations").rglob("*.py")]:
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            bad += [f"{f.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] == "benchmarks"]
    assert not bad


def test_modules_are_small_and_long_functions_say_why():
    for name, f in _modules().items():
        n = len(f.read_text().splitlines())
        assert n <= 500, f"{name} has {n} lines; split it along its jobs"
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > 80:
                    text = "\n".join(f.read_text().splitlines()[node.lineno - 1:node.end_lineno])
                    assert "longer than 80 lines" in text, f"{name}.{node.name} has {length} lines " \
                        "and no comment that says why it must be that long"


def test_the_wheel_ships_only_the_three_packages():
    from setuptools import find_packages

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    tops = set()
    for where in cfg["where"]:
        tops |= {p.split(".")[0] for p in find_packages(str(ROOT / where), include=cfg["include"])}
    assert tops == {"ppobr", "ppobr_trl", "ppobr_sb3"}


def _mapped() -> set[str]:
    text = (ROOT / "docs" / "architecture.md").read_text()
    block = re.search(r"```\nppobr/.*?```", text, re.S).group(0)
    return {"ppobr/" + m for m in re.findall(r"^  ([a-z_]+(?:/[a-z_]+)?\.py)\b", block, re.M)}


def test_the_module_map_names_every_module():
    tree = {str(f.relative_to(ROOT)) for f in LIB.rglob("*.py")}
    mapped = _mapped()
    assert tree - mapped == set(), "modules missing from docs/architecture.md's map"
    assert mapped - tree == set(), "docs/architecture.md's map names modules that do not exist"


@pytest.mark.parametrize("doc", ["README.md", "docs/architecture.md"])
def test_docs_name_no_module_that_is_gone(doc):
    text = (ROOT / doc).read_text()
    for gone in ("ppobr.core", "ppobr/core.py", "ppobr.stacked", "stacked.py", "NumpyMLPPolicy"):
        assert gone not in text, f"{doc} still names {gone}"


def test_the_readme_is_a_doorway():
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines; long tables belong in docs/"
    heads = [ln for ln in lines if ln.startswith("## ")]
    names = [h[3:] for h in heads]
    assert names.index("Tests") > max(i for i, n in enumerate(names) if n.startswith("Quick start"))
    start = lines.index("## Results")
    end = next(i for i in range(start + 1, len(lines)) if lines[i].startswith("## "))
    assert end - start <= 40, f"the Results section has {end - start} lines; at most 40, the rest in docs/"
    assert "docs/results.md" in "\n".join(lines[start:end])
