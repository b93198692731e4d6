"""The ``acldt`` command line: one module per command group, one place for exit codes.

``evaluate``, ``evaluate-all``, ``bode`` (:mod:`.evaluate`); ``optimize``, ``report``
(:mod:`.optimize`); ``calibrate`` (:mod:`.calibrate`); ``bench`` (:mod:`.bench`); ``quantisation``
(:mod:`.quantisation`); ``montecarlo`` (:mod:`.montecarlo`); ``sil`` and the two bus processes ``plant`` /
``fsw`` (:mod:`.sil`); ``measure`` (:mod:`.measure`); ``record`` (:mod:`.record`); ``vcan`` (:mod:`.vcan`). User mistakes exit
with code 2 and one clear message, never a traceback (:mod:`.errors`).
"""

from __future__ import annotations

import os

# One BLAS thread for this process, set before numpy loads: the bench's matrices are 20-40 wide, where
# OpenBLAS threads only add overhead and, on a shared 2-core machine, slow tails (measured: the margin
# tests 81 s with one thread, 249 s with OpenBLAS's default, same machine and load). An explicit
# OPENBLAS_NUM_THREADS in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402 - after the BLAS policy
import sys  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402

from . import bench, calibrate, evaluate, key, measure, montecarlo, optimize, quantisation, record, sil, vcan
from .errors import run_reporting_errors

#: commands that hand their whole argument list to another program's own parser (so their
#: ``--help`` is that program's)
PASS_THROUGH: dict[str, tuple[Callable[[list[str]], int], str]] = {
    "vcan": (vcan.vcan_main, "the vcan bus: up/down (native link or shared guest), status, shell (acldt vcan --help)"),
    "plant": (sil.plant_main, "the plant process alone (python -m plant_sim; acldt plant --help)"),
    "fsw": (sil.fsw_main, "the flight-software process alone (python -m flight_sw; acldt fsw --help)"),
}


def _build() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    p = argparse.ArgumentParser(prog="acldt", description="A software-in-the-loop bench for a launch-vehicle "
                                "load-relief autopilot, and the ACLDT design tool that tunes it.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (evaluate, optimize, montecarlo, calibrate, bench, quantisation, sil, measure, record, key):
        module.register(sub)
    for name, (_, what) in PASS_THROUGH.items():
        sub.add_parser(name, help=what, add_help=False)
    return p, sub


def build_parser() -> argparse.ArgumentParser:
    """The ``acldt`` argument parser with every subcommand registered."""
    return _build()[0]


def command_names() -> tuple[str, ...]:
    """Every ``acldt`` subcommand, in the order of ``acldt --help``."""
    return tuple(_build()[1].choices)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``acldt`` with ``argv`` (default ``sys.argv[1:]``) and return its exit code: the
    command's own, 2 for a user mistake, 1 for a bench that could not run (:mod:`.errors`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASS_THROUGH:
        func = PASS_THROUGH[argv[0]][0]
        return run_reporting_errors(f"acldt {argv[0]}", lambda: func(argv[1:]))
    args = build_parser().parse_args(argv)
    return run_reporting_errors("acldt", lambda: args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
