"""The Python API page's examples are real (docs/api.md): every ```python block followed by a ```text
block is run (in a namespace of its own) and what it prints must be that block; a ```python no-run
block (it needs a bus or minutes) is compiled and its imports are executed. To update the page, run
the block and paste its output."""

from __future__ import annotations

import ast
import contextlib
import io
import re
from pathlib import Path

import pytest

API = Path(__file__).resolve().parent.parent / "docs" / "api.md"
_BLOCK = re.compile(r"^```(?P<tag>[\w -]*)\n(?P<body>.*?)^```\s*$", flags=re.M | re.S)


def blocks(text: str) -> list[tuple[str, str]]:
    """(tag, body) of every fenced block, in order."""
    return [(m["tag"].strip(), m["body"]) for m in _BLOCK.finditer(text)]


def examples(text: str) -> tuple[list[tuple[str, list[str]]], list[str]]:
    """(code, expected output lines) of each run block; the bodies of the no-run blocks."""
    found = blocks(text)
    run, no_run = [], []
    for i, (tag, body) in enumerate(found):
        if tag == "python":
            assert i + 1 < len(found) and found[i + 1][0] == "text", "a python block without its output"
            run.append((body, found[i + 1][1].rstrip("\n").splitlines()))
        elif tag == "python no-run":
            no_run.append(body)
    return run, no_run


RUN, NO_RUN = examples(API.read_text(encoding="utf-8"))


def test_the_api_page_has_examples_of_both_kinds():
    assert len(RUN) >= 3 and len(NO_RUN) >= 1


@pytest.mark.parametrize("code, expected", RUN, ids=[f"example-{i + 1}" for i in range(len(RUN))])
def test_the_api_example_prints_what_the_page_shows(code: str, expected: list[str]):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(API), "exec"), {"__name__": "__api_example__"})  # noqa: S102 - the page's own code
    assert [line.rstrip() for line in out.getvalue().splitlines()] == expected


@pytest.mark.parametrize("code", NO_RUN, ids=[f"no-run-{i + 1}" for i in range(len(NO_RUN))])
def test_the_api_examples_that_need_a_bus_compile_and_import(code: str):
    tree = ast.parse(code)
    imports = ast.Module(body=[n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))], type_ignores=[])
    exec(compile(imports, str(API), "exec"), {})  # noqa: S102 - every name the example imports exists
