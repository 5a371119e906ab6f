"""The shape of the tree: the module map in docs/architecture.md names every module, and the
layering holds (arrows point down, the library never imports its benchmarks, small modules,
and a wheel of four packages)."""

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


def test_the_wheel_ships_only_its_four_packages():
    from setuptools import find_packages

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    tops = set()
    for where in cfg["where"]:
        tops |= {p.split(".")[0] for p in find_packages(str(ROOT / where), include=cfg["include"])}
    assert tops == {"ppobr", "ppobr_trl", "ppobr_sb3", "ppobr_verl"}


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


# ---------------------------------------------------------------------------- one formula, one place
FORMULAS = {
    "the symmetric-by-default upper threshold (functional.upper_threshold)":
        r"\b(?!None\b)[\w.\[\]]+ if ([\w.\[\]]*high\w*) is None else \1\b",
    "the clip bounds (functional.clip_bounds)":
        r"\b1(\.0)? [-+] \(?((self|args|config|w)\.)?(eps|epsilon|coef|cliprange)\w*\b(?! \*)",
    "the k3 KL estimate (functional.kl_estimate)": r"\( \w*ratio\w* - 1(\.0)? \) - \w*log_ratio",
    "the KL-penalty objective (functional.kl_penalty_objective)": r"- \w*(beta|coef)\w* \* (\w*kl\b|\( \w*ratio)",
    "the Gaussian log-density or entropy (functional.gaussian_*)": r"LOG_2PI|log \( 2 \* (math\.|np\.|torch\.)?pi",
    "the categorical entropy (functional.categorical_*, np_categorical_entropy)":
        r"\* \w*logp\w* \)\.sum|\(\s*\w*p\w* \* \w*log_?p\w* \)",
    "the clipped surrogate (functional.clipped_objective)": r"minimum \( \w*ratio\w* \* \w*adv",
    "the value clip (functional.value_error)": r"\.clamp \( - [\w.]*clip\w* , [\w.]*clip\w* \)",
}
"""A formula of :mod:`ppobr.functional` written out again: a regex over the code with comments
and strings dropped and tokens joined by one space (``.`` unspaced)."""

FORMULA_HOMES = {"ppobr/functional.py"}


def _code(f: Path) -> str:
    import io
    import tokenize

    keep = [t.string for t in tokenize.generate_tokens(io.StringIO(f.read_text()).readline)
            if t.type not in (tokenize.COMMENT, tokenize.STRING, tokenize.NL, tokenize.NEWLINE,
                              tokenize.INDENT, tokenize.DEDENT)]
    return re.sub(r" ?\. ?", ".", " ".join(keep))


def _second_definitions(files) -> list[str]:
    found = []
    for f in files:
        code = _code(f)
        for what, rx in FORMULAS.items():
            for m in re.finditer(rx, code):
                found.append(f"{f.relative_to(ROOT)}: {what}: {m.group(0)!r}")
    return found


def _code_files() -> list[Path]:
    files = [*LIB.rglob("*.py"), *(ROOT / "integrations").rglob("*.py"), *(ROOT / "benchmarks").rglob("*.py")]
    return [f for f in files if str(f.relative_to(ROOT)) not in FORMULA_HOMES]


def test_each_formula_is_written_once():
    """The fast path, the trainers, the integrations and the benchmarks call ppobr.functional;
    none re-types one of its formulas (docs/architecture.md: one formula, one place)."""
    found = _second_definitions(_code_files())
    assert not found, "a formula of ppobr/functional.py written a second time:\n" + "\n".join(found)


@pytest.mark.parametrize("line", [
    "lo, hi = 1.0 - coef, 1.0 + (coef if coef_high is None else coef_high)",
    "high = w.epsilon if w.epsilon_high is None else w.epsilon_high",
    "kl = (ratio - 1.0) - log_ratio",
    "loss = -(ratio * adv - beta * kl).mean()",
    "logp = (-0.5 * z * z - logstd - 0.5 * LOG_2PI).sum(-1)",
    "entropy = -(p * logp_all).sum(-1)",
    "obj = torch.minimum(ratio * adv, clipped * adv)",
    "dc = old + (v - old).clamp(-settings.value_clip, settings.value_clip) - ret",
])
def test_a_second_definition_is_caught(tmp_path, line):
    f = tmp_path / "copy.py"
    f.write_text(f"def f(ratio, adv, coef, coef_high, log_ratio, beta, kl, z, logstd, p, logp_all, clipped, w):\n"
                 f"    {line}\n")
    code = _code(f)
    assert any(re.search(rx, code) for rx in FORMULAS.values()), f"the layout test does not see {line!r}"
