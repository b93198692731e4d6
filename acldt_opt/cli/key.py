"""``acldt key init`` / ``acldt key rotate`` / ``acldt key path``: the bench's secret key (docs/security.md).

No output names a key: only the file and what was done."""

from __future__ import annotations

import argparse
from pathlib import Path

from bus_defs.keyring import rotate_key
from bus_defs.state import STATE_HELP
from flight_sw.upload import BenchKeyError, default_key_path, init_key

from ..errors import UsageError


def cmd_key(args: argparse.Namespace) -> int:
    """``acldt key init|rotate|path``: write a new bench key (mode 0600), replace it by a new one
    (the old kept as the previous key), or print where it is. Exit 0; an existing key for ``init``
    (without ``--if-missing``), or no usable key (``init --if-missing``, ``rotate``), exits with 2."""
    path = Path(args.path) if args.path else default_key_path()
    if args.action == "path":
        print(path)
        return 0
    if args.action == "rotate":
        try:
            rotate_key(path)
        except BenchKeyError as exc:
            raise UsageError(f"no key to rotate: {exc}") from None
        print(f"new bench key written to {path} (mode 0600), the previous one kept as its second line; "
              "running nodes take the new key at their next RESET, which the tuner signs with it")
        return 0
    try:
        made = init_key(path, exist_ok=args.if_missing)
    except BenchKeyError as exc:
        raise UsageError(str(exc)) from None
    print(f"{'new bench key written to' if made else 'bench key already there:'} {path} (mode 0600)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``key`` subcommand to ``sub``."""
    s = sub.add_parser("key", help="the bench's secret key (init, rotate, path)", epilog=STATE_HELP)
    s.add_argument("action", choices=("init", "rotate", "path"),
                   help="init: write a new random key (mode 0600, never overwrites); rotate: replace the key by a "
                   "new random one, keeping the old as the previous key (the running nodes take the new one at "
                   "their next RESET); path: print where it is")
    s.add_argument("--path", metavar="FILE", help="key file (default: $ACLDT_BENCH_KEY, else bench.key in "
                   "$ACLDT_STATE_DIR or the checkout's .acldt/)")
    s.add_argument("--if-missing", action="store_true",
                   help="init: keep an existing (valid) key instead of refusing")
    s.set_defaults(func=cmd_key)
