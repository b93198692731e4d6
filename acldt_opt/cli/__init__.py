"""The ``acldt`` command line: one module per command group, one place for exit codes.

``evaluate``, ``evaluate-all``, ``bode`` (:mod:`.evaluate`); ``optimize``, ``report``
(:mod:`.optimize`); ``calibrate`` (:mod:`.calibrate`); ``bench`` (:mod:`.bench`); ``quantisation``
(:mod:`.quantisation`); ``montecarlo`` (:mod:`.montecarlo`); ``sil`` and the two bus processes ``plant`` /
``fsw`` (:mod:`.sil`); ``measure`` (:mod:`.measure`); ``record`` (:mod:`.record`); ``vcan`` (:mod:`.vcan`).
User mistakes exit with code 2 and one clear message, never a traceback (:mod:`.errors`).
"""

from __future__ import annotations

import os

# One BLAS thread for this process, set before numpy loads: the bench's matrices are 20-40 wide, where
# OpenBLAS threads only add overhead and, on a shared 2-core machine, slow tails (measured: the margin
# tests 81 s with one thread, 249 s with OpenBLAS's default, same machine and load). An explicit
# OPENBLAS_NUM_THREADS in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402 - after the BLAS policy
import importlib  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from types import ModuleType  # noqa: E402

from .errors import run_reporting_errors  # noqa: E402

#: each command and the module of this package that registers it (in the order of ``acldt --help``):
#: a command imports its own module only, so ``acldt sil`` does not load the optimisers, SciPy's
#: signal and statistics packages or the plots (in the one-CPU guest every bench run starts a CLI)
COMMAND_MODULES: dict[str, str] = {
    "evaluate": "evaluate", "evaluate-all": "evaluate", "bode": "evaluate",
    "optimize": "optimize", "report": "optimize",
    "montecarlo": "montecarlo", "calibrate": "calibrate", "bench": "bench", "quantisation": "quantisation",
    "sil": "sil", "measure": "measure", "record": "record", "key": "key",
}

#: commands that hand their whole argument list to another program's own parser (so their
#: ``--help`` is that program's): (module, its entry point, the line of ``acldt --help``)
PASS_THROUGH: dict[str, tuple[str, str, str]] = {
    "vcan": ("vcan", "vcan_main",
             "the vcan bus: up/down (native link or shared guest), status, shell (acldt vcan --help)"),
    "plant": ("sil", "plant_main", "the plant process alone (python -m plant_sim; acldt plant --help)"),
    "fsw": ("sil", "fsw_main", "the flight-software process alone (python -m flight_sw; acldt fsw --help)"),
}


def _module(name: str) -> ModuleType:
    return importlib.import_module(f"{__name__}.{name}")


def _build(only: str | None = None) -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """The parser with every command (``only``: with the module of that one command alone)."""
    p = argparse.ArgumentParser(prog="acldt", description="A software-in-the-loop bench for a launch-vehicle "
                                "load-relief autopilot, and the ACLDT design tool that tunes it.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = [COMMAND_MODULES[only]] if only else list(dict.fromkeys(COMMAND_MODULES.values()))
    for name in modules:
        _module(name).register(sub)
    if only is None:
        for name, (_, _, what) in PASS_THROUGH.items():
            sub.add_parser(name, help=what, add_help=False)
    return p, sub


def build_parser() -> argparse.ArgumentParser:
    """The ``acldt`` argument parser with every subcommand registered."""
    return _build()[0]


def command_names() -> tuple[str, ...]:
    """Every ``acldt`` subcommand, in the order of ``acldt --help``."""
    return tuple(_build()[1].choices)


def pass_through(name: str) -> Callable[[list[str]], int]:
    """The entry point of the pass-through command ``name`` (``vcan``, ``plant``, ``fsw``)."""
    module, func, _ = PASS_THROUGH[name]
    return getattr(_module(module), func)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``acldt`` with ``argv`` (default ``sys.argv[1:]``) and return its exit code: the
    command's own, 2 for a user mistake, 1 for a bench that could not run (:mod:`.errors`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASS_THROUGH:
        func = pass_through(argv[0])
        return run_reporting_errors(f"acldt {argv[0]}", lambda: func(argv[1:]))
    only = argv[0] if argv and argv[0] in COMMAND_MODULES else None
    args = _build(only)[0].parse_args(argv)
    return run_reporting_errors("acldt", lambda: args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
