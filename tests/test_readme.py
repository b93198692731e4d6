"""The README's example output is real: every ```console block's ``$ acldt ...`` command is run
in-process through :func:`acldt_opt.cli.main` and its printed output compared with the README text
(trailing spaces stripped). To update the README, run the command and paste its output."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from acldt_opt.cli import main

README = Path(__file__).resolve().parent.parent / "README.md"


def console_examples(text: str) -> list[tuple[str, list[str]]]:
    """(command line, expected output lines) of every ``$ acldt`` line of every ```console block."""
    out: list[tuple[str, list[str]]] = []
    for block in re.findall(r"^```console\n(.*?)^```", text, flags=re.M | re.S):
        for line in block.splitlines():
            if line.startswith("$ "):
                out.append((line[2:].strip(), []))
            elif out:
                out[-1][1].append(line.rstrip())
    return out


EXAMPLES = console_examples(README.read_text(encoding="utf-8"))


def test_the_readme_has_console_examples():
    assert EXAMPLES and all(cmd.startswith("acldt ") for cmd, _ in EXAMPLES)


@pytest.mark.parametrize("command, expected", EXAMPLES, ids=[cmd for cmd, _ in EXAMPLES])
def test_readme_example_output_is_what_the_command_prints(capsys, command, expected):
    main(shlex.split(command)[1:])
    printed = [line.rstrip() for line in capsys.readouterr().out.splitlines()]
    while expected and not expected[-1]:
        expected = expected[:-1]
    assert printed == expected
