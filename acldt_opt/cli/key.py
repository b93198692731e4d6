"""``acldt key init`` / ``acldt key path``: the bench's secret commit key (docs/security.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from flight_sw.upload import BenchKeyError, default_key_path, init_key

from ..errors import UsageError


def cmd_key(args: argparse.Namespace) -> int:
    """``acldt key init|path``: write a new bench key (mode 0600) or print where it is. Exit 0;
    an existing key (without ``--if-missing``) or an invalid one exits with 2."""
    path = Path(args.path) if args.path else default_key_path()
    if args.action == "path":
        print(path)
        return 0
    try:
        made = init_key(path, exist_ok=args.if_missing)
    except BenchKeyError as exc:
        raise UsageError(str(exc)) from None
    print(f"{'new bench key written to' if made else 'bench key already there:'} {path} (mode 0600)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``key`` subcommand to ``sub``."""
    s = sub.add_parser("key", help="the bench's secret parameter-commit key (init, path)")
    s.add_argument("action", choices=("init", "path"),
                   help="init: write a new random key (mode 0600, never overwrites); path: print where it is")
    s.add_argument("--path", metavar="FILE", help="key file (default: $ACLDT_BENCH_KEY or ~/.config/acldt/bench.key)")
    s.add_argument("--if-missing", action="store_true",
                   help="init: keep an existing (valid) key instead of refusing")
    s.set_defaults(func=cmd_key)
