"""Meta-test: every test the docs name exists in tests/.

The docs' requirement tables name the tests that verify each requirement, in cells like
``test_x.py::test_name``, ``::test_name`` (the file last named in the same table), ``test_x.py::test_*``
(a pattern: at least one test matches), ``test_x.py`` (the file) or a bare ``test_name``; prose may
name tests the same way. Test names are collected by parsing the test files with :mod:`ast`
(module-level ``test_*`` functions and ``test_*`` methods of ``Test*`` classes), so nothing is imported.
"""

from __future__ import annotations

import ast
import fnmatch
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted((ROOT / "docs").glob("*.md"))
TESTS = Path(__file__).resolve().parent

def collect_test_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name.startswith("test_"):
            names.add(node.name)
        elif isinstance(node, ast.ClassDef) and node.name.startswith("Test"):
            names |= {f.name for f in node.body
                      if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) and f.name.startswith("test_")}
    return names


TEST_FILES: dict[str, set[str]] = {p.name: collect_test_names(p) for p in sorted(TESTS.glob("test_*.py"))}
ALL_TESTS: set[str] = set().union(*TEST_FILES.values())

_REF = re.compile(r"^(?:tests/)?(?P<file>test_\w+\.py)?(?:::(?P<name>[\w*]+))?$")
_BARE = re.compile(r"^test_\w+$")


def references(text: str) -> list[tuple[int, str, tuple[str, ...], str | None]]:
    """(line, reference, files, test name or pattern) of every test the page names in backticks.
    ``files`` is where the test must be: the file the reference names; for ``::name`` inside a
    table, any file named in that table (the pages use ``::`` both for "the file just named" and
    for "the table's main file"); for a bare name or ``::name`` in prose, any test file (``()``)."""
    lines = text.splitlines()
    spans: list[tuple[int, bool, str]] = []
    for lineno, line in enumerate(lines, 1):
        for span in re.findall(r"`([^`]+)`", line):
            spans.append((lineno, line.lstrip().startswith("|"), span.strip()))
    parsed = []
    for lineno, in_table, span in spans:
        if _BARE.match(span):
            parsed.append((lineno, in_table, span, None, span))
            continue
        m = _REF.match(span) if span.startswith(("test_", "::test_", "tests/test_")) else None
        if m and (m["file"] or m["name"]):
            parsed.append((lineno, in_table, span, m["file"], m["name"]))
    # the tables: runs of consecutive table lines
    table_of: dict[int, int] = {}
    t = 0
    for lineno, line in enumerate(lines, 1):
        if line.lstrip().startswith("|"):
            if lineno - 1 not in table_of:
                t += 1
            table_of[lineno] = t
    files_of: dict[int, set[str]] = {}
    for lineno, in_table, _, file, _ in parsed:
        if in_table and file:
            files_of.setdefault(table_of[lineno], set()).add(file)
    out = []
    for lineno, in_table, span, file, name in parsed:
        if file:
            files: tuple[str, ...] = (file,)
        elif in_table and span.startswith("::"):
            files = tuple(sorted(files_of.get(table_of[lineno], ())))
        else:
            files = ()
        out.append((lineno, span, files, name))
    return out


def missing_tests(page: Path) -> list[str]:
    """The references on ``page`` that name no existing test file or test."""
    bad = []
    for lineno, span, files, name in references(page.read_text(encoding="utf-8")):
        where = f"{page.name}:{lineno} `{span}`"
        absent = [f for f in files if f not in TEST_FILES]
        if len(files) == 1 and absent:
            bad.append(f"{where}: no tests/{files[0]}")
            continue
        if name is None:
            continue
        pool = set().union(*(TEST_FILES.get(f, set()) for f in files)) if files else ALL_TESTS
        if "*" in name:
            if not fnmatch.filter(pool, name):
                bad.append(f"{where}: no test matches in {', '.join(files) or 'tests/'}")
        elif name not in pool:
            bad.append(f"{where}: no test {name} in {', '.join(files) or 'tests/'}")
    return bad


def test_the_reference_parser():
    text = ("| A-1 | x | `test_a.py::test_one`, `::test_two` |\n"
            "| A-2 | y | `::test_three`, `test_b.py::test_*`, `acldt report` |\n"
            "\nprose `tests/test_c.py` and `::test_four` and `test_five`\n")
    assert [(s, f, n) for _, s, f, n in references(text)] == [
        ("test_a.py::test_one", ("test_a.py",), "test_one"),
        ("::test_two", ("test_a.py", "test_b.py"), "test_two"),  # any file of the table
        ("::test_three", ("test_a.py", "test_b.py"), "test_three"),
        ("test_b.py::test_*", ("test_b.py",), "test_*"),
        ("tests/test_c.py", ("test_c.py",), None),
        ("::test_four", (), "test_four"),  # outside a table: any test file
        ("test_five", (), "test_five"),
    ]


def test_a_missing_test_is_reported(tmp_path):
    page = tmp_path / "x.md"
    page.write_text("| R-1 | r | `test_docs.py::test_the_reference_parser`, `::test_that_was_never_written` |\n"
                    "\n| R-2 | r | `test_nothing.py` |\n", encoding="utf-8")
    assert missing_tests(page) == [
        "x.md:1 `::test_that_was_never_written`: no test test_that_was_never_written in test_docs.py",
        "x.md:3 `test_nothing.py`: no tests/test_nothing.py",
    ]


@pytest.mark.parametrize("page", DOCS, ids=[p.name for p in DOCS])
def test_every_test_the_docs_name_exists(page):
    missing = missing_tests(page)
    assert not missing, "\n".join(missing)
