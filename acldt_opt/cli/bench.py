"""``acldt bench``: transient runs and margin evaluations per second, in this process."""

from __future__ import annotations

import argparse


def cmd_bench(args: argparse.Namespace) -> int:
    from ..analysis.benchmark import main

    return main(["--quick"] if args.quick else [])


def register(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help="transient runs per second (single and batched) and margin evaluations")
    b.add_argument("--quick", action="store_true", help="fewer repetitions and smaller batches")
    b.set_defaults(func=cmd_bench)
