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

#: each command's line in ``acldt --help``, in its order: the top-level help is built from this table
#: alone, so that it imports no command module (under 0.1 s instead of 2-4 s; each module's own
#: ``help=`` is the same text, which tests/test_cli.py keeps in step)
COMMAND_HELP: dict[str, str] = {
    "evaluate": "margins and Max alpha of one design point of a case",
    "evaluate-all": "all ten published points beside the published Max alpha",
    "bode": "Bode and Nichols plots of the loop with the margins marked",
    "optimize": "optimise a case's design parameters (ACLDT or a modern method)",
    "report": "the six-case table: ACLDT and a modern method from the published starting points "
              "(report.md, report.png)",
    "montecarlo": "Monte Carlo dispersion campaign of one design (on Dask)",
    "calibrate": "fit the vehicle to the study's published margins and Max alpha",
    "bench": "the evaluator's speed: compiled vs numpy transient, batched vs scalar margins, JIT first-call "
             "cost (--optimize: both optimisers on case 3)",
    "quantisation": "word-length study: Max alpha, margins and dc error of the fixed-point law per word length, "
                    "against float64",
    "sil": "one transient through the CAN bus (plant + flight software processes on vcan)",
    "measure": "measure the loop on the running bench (injected dwells): margins beside the analytic ones",
    "record": "attach the bus → Rerun recorder to a bus (every frame, decoded with the DBC)",
    "key": "the bench's secret key (init, rotate, path)",
}

#: commands that hand their whole argument list to another program's own parser (so their
#: ``--help`` is that program's): (module, its entry point, the line of ``acldt --help``)
PASS_THROUGH: dict[str, tuple[str, str, str]] = {
    "vcan": ("vcan", "vcan_main",
             "the vcan bus: up/down (native link or shared guest), status, shell (acldt vcan --help)"),
    "plant": ("sil", "plant_main", "the plant process alone (python -m plant_sim; acldt plant --help)"),
    "fsw": ("sil", "fsw_main", "the flight-software process alone (python -m flight_sw; acldt fsw --help)"),
}


_DESCRIPTION = "A software-in-the-loop bench for a launch-vehicle load-relief autopilot, and the ACLDT design tool " \
               "that tunes it."


def _module(name: str) -> ModuleType:
    return importlib.import_module(f"{__name__}.{name}")


def _build(only: str | None = None) -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """The parser with every command (``only``: with the module of that one command alone)."""
    p = argparse.ArgumentParser(prog="acldt", description=_DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = [COMMAND_MODULES[only]] if only else list(dict.fromkeys(COMMAND_MODULES.values()))
    for name in modules:
        _module(name).register(sub)
    if only is None:
        for name, (_, _, what) in PASS_THROUGH.items():
            sub.add_parser(name, help=what, add_help=False)
    return p, sub


def _top_level() -> argparse.ArgumentParser:
    """The parser of ``acldt`` without a command, ``acldt --help`` or an unknown command: every command
    listed from :data:`COMMAND_HELP` and :data:`PASS_THROUGH`, no command module imported."""
    p = argparse.ArgumentParser(prog="acldt", description=_DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, what in COMMAND_HELP.items():
        sub.add_parser(name, help=what, add_help=False)
    for name, (_, _, what) in PASS_THROUGH.items():
        sub.add_parser(name, help=what, add_help=False)
    return p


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
    if not argv or argv[0] not in COMMAND_MODULES:
        _top_level().parse_args(argv)  # prints the help, or the usage error (exit 2), and exits
    args = _build(argv[0])[0].parse_args(argv)
    try:
        return run_reporting_errors("acldt", lambda: args.func(args))
    finally:
        if getattr(args, "serve", False):  # --serve: kept up once the report is out (docs/rerun.md)
            from ..record.session import finish_serving

            finish_serving()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
