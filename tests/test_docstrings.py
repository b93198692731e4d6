"""Every public function and class in scope has a docstring that says what it does or returns.

In scope (a name is public when it does not start with ``_``; for a public class its public methods
count too, properties included; nested functions do not):

* (a) the command line: every module of ``acldt_opt/cli/``, its module-level functions and classes;
* (b) each package's face: for every package and sub-package of ``bus_defs``, ``plant_sim``,
  ``flight_sw``, ``acldt_opt``, the functions and classes its ``__init__.py`` defines, and those it
  re-exports: every name in its ``__all__`` (or, without ``__all__``, every name it imports from
  the project), followed through ``from .x import a, b`` to the module that defines it;
* (c) the pure cores: the modules that compute, without a bus, a process, a clock or a plot, what
  README.md's package table says each package owns, listed in :data:`CORES` with the table's words.
  Processes and bus I/O (nodes, launcher, tuner, vcan, recorder), plots, recordings, reports and
  benchmarks are not cores.

A docstring is missing when there is none, when it is empty, or when it only repeats the name
(``Run.`` on ``run``). The files :data:`EXCLUDED` lists are skipped; each says why. Nothing
is imported: the files are parsed with :mod:`ast`.
"""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("bus_defs", "plant_sim", "flight_sw", "acldt_opt")

#: (c) the pure cores, by README.md's package table (the phrase each one implements)
CORES: dict[str, str] = {
    # bus_defs: "the DBC, frame look-ups, the codec, E2E protection, receive checks and cycle assembly"
    "bus_defs/dbc.py": "the DBC",
    "bus_defs/database.py": "frame look-ups",
    "bus_defs/codec.py": "the codec",
    "bus_defs/e2e.py": "E2E protection",
    "bus_defs/receive.py": "receive checks and cycle assembly",
    # plant_sim: "vehicle data (TOML, validated), equations of motion, actuator, IMU, wind, RK4"
    "plant_sim/vehicle.py": "vehicle data (TOML, validated)",
    "plant_sim/eom.py": "equations of motion",
    "plant_sim/actuator.py": "actuator",
    "plant_sim/imu.py": "IMU",
    "plant_sim/wind.py": "wind",
    "plant_sim/integrate.py": "RK4",
    "plant_sim/plant.py": "one 10 ms cycle of those pieces (docs/plant_sim.md: the pure pieces)",
    "plant_sim/linear.py": "equations of motion (linearised)",
    # flight_sw: "the control law (pure step function: float64 and fixed point) and its backends
    # registry, ..., w-plane filters, the parameter table, the upload protocol"; the rate group and
    # the parameter store are the process's pure logic (docs/fsw_process.md, FSWP-8, FSWP-9)
    "flight_sw/law.py": "the control law (float64)",
    "flight_sw/law_fixed.py": "the control law (fixed point)",
    "flight_sw/backends.py": "its backends registry",
    "flight_sw/filters.py": "w-plane filters",
    "flight_sw/params.py": "the parameter table",
    "flight_sw/upload.py": "the upload protocol",
    "flight_sw/param_store.py": "the parameter store (pure, FSWP-9)",
    "flight_sw/rate_group.py": "the rate group (pure, FSWP-8)",
    # acldt_opt/analysis: "the published cases, the linear sampled loop, frequency response and the
    # five margins (and the true margins), the in-process transient, the evaluator ... and the robust
    # evaluator over the off-nominal conditions"
    "acldt_opt/analysis/cases.py": "the published cases",
    "acldt_opt/analysis/law_z.py": "the linear sampled loop",
    "acldt_opt/analysis/frequency.py": "frequency response",
    "acldt_opt/analysis/margins.py": "the five margins",
    "acldt_opt/analysis/fast_margins.py": "the five margins (batched refinement)",
    "acldt_opt/analysis/true_margins.py": "the true margins",
    "acldt_opt/analysis/transient.py": "the in-process transient",
    "acldt_opt/analysis/linear_transient.py": "the in-process transient (exact linear loop)",
    "acldt_opt/analysis/evaluator.py": "the evaluator",
    "acldt_opt/analysis/robust_evaluator.py": "the robust evaluator",
    "acldt_opt/analysis/conditions.py": "the off-nominal conditions",
    # acldt_opt/optimize: "the optimisation problem, the method registry, the ACLDT and its LP, the
    # modern methods, the feasibility phase" (the evaluation journal writes files: not a core)
    "acldt_opt/optimize/problem.py": "the optimisation problem",
    "acldt_opt/optimize/methods.py": "the method registry",
    "acldt_opt/optimize/acldt.py": "the ACLDT",
    "acldt_opt/optimize/lp.py": "its LP",
    "acldt_opt/optimize/modern.py": "the modern methods",
    "acldt_opt/optimize/scaled.py": "the modern methods and the feasibility phase (their shared pieces)",
    "acldt_opt/optimize/feasibility.py": "the feasibility phase",
    # acldt_opt/vehicle: "the fit of the vehicle to the study's published sets"
    "acldt_opt/vehicle/calibrate.py": "the vehicle calibration",
    # acldt_opt/measure: "the test points, ..., the estimate and its margins"
    "acldt_opt/measure/plan.py": "the test points",
    "acldt_opt/measure/estimate.py": "the estimate and its margins",
}

#: files left out of the rule, each with the reason (none today)
EXCLUDED: dict[str, str] = {}

_FUNCS = (ast.FunctionDef, ast.AsyncFunctionDef)


def _public(name: str) -> bool:
    return not name.startswith("_")


def _excluded(rel: str) -> bool:
    return any(rel == pat or (pat.endswith("/*") and rel.startswith(pat[:-1])) for pat in EXCLUDED)


@cache
def _tree(rel: str) -> ast.Module:
    return ast.parse((ROOT / rel).read_text(encoding="utf-8"), filename=rel)


def _module_file(dotted: str) -> str | None:
    """The file (relative to the root) of the project module ``dotted``, or None."""
    base = Path(*dotted.split("."))
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if (ROOT / cand).is_file():
            return cand.as_posix()
    return None


def _dotted(rel: str) -> str:
    parts = list(Path(rel).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _from_module(rel: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = _dotted(rel).split(".")
    if not rel.endswith("__init__.py"):
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _entries(rel: str, node: ast.AST) -> list[tuple[str, str, ast.AST]]:
    """``(file, qualified name, node)`` of a public function or class and its public methods."""
    out = [(rel, node.name, node)]
    if isinstance(node, ast.ClassDef):
        out += [(rel, f"{node.name}.{m.name}", m) for m in node.body
                if isinstance(m, _FUNCS) and _public(m.name)]
    return out


def module_entries(rel: str) -> list[tuple[str, str, ast.AST]]:
    """Every module-level public function and class of ``rel`` (with public methods)."""
    out = []
    for node in _tree(rel).body:
        if isinstance(node, (*_FUNCS, ast.ClassDef)) and _public(node.name):
            out += _entries(rel, node)
    return out


def _definition(rel: str, name: str, depth: int = 0) -> tuple[str, ast.AST] | None:
    """Where ``name`` as seen in ``rel`` is defined (following re-exports), if a function or class."""
    if depth > 10:
        return None
    for node in _tree(rel).body:
        if isinstance(node, (*_FUNCS, ast.ClassDef)) and node.name == name:
            return rel, node
        if isinstance(node, ast.ImportFrom):
            for alias in node.names:
                if (alias.asname or alias.name) == name:
                    src = _module_file(_from_module(rel, node))
                    return None if src is None else _definition(src, alias.name, depth + 1)
    return None


def face_entries(init: str) -> list[tuple[str, str, ast.AST]]:
    """The functions and classes the package ``init`` (its ``__init__.py``) defines or re-exports."""
    tree = _tree(init)
    names: list[str] | None = None
    for node in tree.body:
        if (isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__"
                                                 for t in node.targets)):
            names = list(ast.literal_eval(node.value))
    if names is None:
        names = [(a.asname or a.name) for n in tree.body if isinstance(n, ast.ImportFrom)
                 and _module_file(_from_module(init, n)) for a in n.names]
    names += [n.name for n in tree.body if isinstance(n, (*_FUNCS, ast.ClassDef))]
    out = []
    for name in dict.fromkeys(names):
        found = _definition(init, name) if _public(name) else None
        if found is not None:
            src, node = found
            out += _entries(src, node)
    return out


def in_scope() -> list[tuple[str, str, ast.AST]]:
    """(a) + (b) + (c), each entry once, excluded files left out."""
    files = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "acldt_opt" / "cli").glob("*.py"))
    entries = [e for rel in files for e in module_entries(rel)]
    inits = sorted(p.relative_to(ROOT).as_posix()
                   for pkg in PACKAGES for p in (ROOT / pkg).rglob("__init__.py"))
    entries += [e for init in inits for e in face_entries(init)]
    entries += [e for rel in CORES for e in module_entries(rel)]
    seen: dict[tuple[str, int], tuple[str, str, ast.AST]] = {}
    for rel, name, node in entries:
        if not _excluded(rel):
            seen.setdefault((rel, node.lineno), (rel, name, node))
    return list(seen.values())


def _words(text: str) -> str:
    return " ".join(re.findall(r"[a-z0-9]+", text.lower()))


def docstring_problem(name: str, node: ast.AST) -> str | None:
    """Why ``node``'s docstring does not count (``"missing"``, ``"empty"``, ``"repeats the name"``),
    or None when it is a real one."""
    doc = ast.get_docstring(node)
    if doc is None:
        return "missing"
    if not doc.strip():
        return "empty"
    short = name.rsplit(".", 1)[-1]
    if _words(doc) in {_words(short), _words(short.replace("_", " "))}:
        return "repeats the name"
    return None


def undocumented() -> list[str]:
    """``file:line name (problem)`` of every entry in scope without a real docstring."""
    out = []
    for rel, name, node in in_scope():
        problem = docstring_problem(name, node)
        if problem:
            out.append(f"{rel}:{node.lineno} {name} ({problem})")
    return sorted(out)


def test_every_public_function_in_scope_has_a_docstring():
    missing = undocumented()
    assert not missing, f"{len(missing)} public functions/classes without a docstring:\n" + "\n".join(missing)


def test_the_scope_is_what_the_rule_says():
    for rel in [*CORES, *(p for p in EXCLUDED if not p.endswith("/*"))]:
        assert (ROOT / rel).is_file(), rel
    names = {(rel, name) for rel, name, _ in in_scope()}
    assert ("acldt_opt/cli/errors.py", "run_reporting_errors") in names          # (a)
    assert ("acldt_opt/report/__init__.py", "build_report") in names            # (b), defined
    assert ("acldt_opt/optimize/problem.py", "Problem") in names                # (b), (c)
    assert any(rel == "acldt_opt/optimize/lp.py" for rel, _ in names)            # (c)
    assert not any(rel.startswith("bus_defs/uml/") for rel, _ in names)          # excluded


@pytest.mark.parametrize("source,problem", [
    ("def f():\n    pass\n", "missing"),
    ('def f():\n    """"""\n', "empty"),
    ('def f():\n    """   """\n', "empty"),
    ('def run_cases():\n    """Run cases."""\n', "repeats the name"),
    ('def run_cases():\n    """run_cases"""\n', "repeats the name"),
    ('def run_cases():\n    """Both optimisers on every case; results by case."""\n', None),
])
def test_the_checker_finds_a_missing_empty_or_name_only_docstring(source, problem):
    node = ast.parse(source).body[0]
    assert docstring_problem(node.name, node) == problem
