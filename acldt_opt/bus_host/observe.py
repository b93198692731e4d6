"""Watching the bus without losing a frame, and saying so (docs/vcan.md, "Observers").

A lockstep run puts some 12,000 frames on the bus in a fraction of a second (500 cycles of 23 ten-ms
frames and the rest); a reader with the kernel's default receive buffer (``net.core.rmem_default``,
208 KiB: about 230 CAN frames) that is not scheduled for a few milliseconds loses most of them. So

* every guest this package boots raises the default and the limit to :data:`OBSERVER_RCVBUF` (init.sh),
  so that any reader in it (``candump -L vcan0`` typed in ``acldt vcan shell``, a user's python-can
  script) keeps a whole run; the bench's own readers ask for their buffer themselves;
* :func:`tx_packets` is the interface's count of frames sent (a vcan counts each frame once), the
  bench's count that an observer compares what it saw with;
* run as a program (``python observe.py --channel vcan0 -- CMD ...``, by path: standard library only,
  so that it runs in a guest before anything else is imported), it runs CMD and then prints on stderr
  how many frames crossed the bus while CMD ran: ``acldt vcan shell`` runs every command through it.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
from pathlib import Path

__all__ = ["OBSERVER_RCVBUF", "carried_line", "default_rcvbuf", "main", "tx_packets"]

#: The receive buffer (bytes) an observer gets by default in a guest: what ``candump -r 16777216``
#: obtains (the kernel doubles a requested size), room for a whole lockstep run.
OBSERVER_RCVBUF = 32 << 20


def tx_packets(channel: str, sys_root: str = "/sys") -> int | None:
    """Frames sent on ``channel`` since the link was created (``statistics/tx_packets``), or None
    where the interface or its statistics are not visible."""
    try:
        return int(Path(sys_root, "class", "net", channel, "statistics", "tx_packets").read_text())
    except (OSError, ValueError):
        return None


def default_rcvbuf(proc_root: str = "/proc") -> int | None:
    """The receive buffer (bytes) a socket gets without asking (``net.core.rmem_default``), or None."""
    try:
        return int(Path(proc_root, "sys", "net", "core", "rmem_default").read_text())
    except (OSError, ValueError):
        return None


def carried_line(prog: str, channel: str, before: int | None, after: int | None) -> str:
    """The line that says how many frames crossed ``channel`` while a command ran."""
    if before is None or after is None:
        return f"{prog}: {channel}: the interface's frame count is not readable here"
    return (f"{prog}: {channel} carried {after - before} frames while the command ran (the interface's "
            f"tx_packets); a capture of all of them has as many lines")


def _ignore(signum: int, frame: object) -> None:
    """A handler that does nothing: the command (same process group) takes Ctrl-C and SIGTERM, this
    wrapper outlives it to say what the bus carried (an exec resets a handler, never SIG_IGN)."""


def main(argv: list[str] | None = None) -> int:
    """Run the command after ``--``, then print on stderr how many frames ``--channel`` carried
    meanwhile; return the command's exit status (128+N if signal N killed it, 127 if not found)."""
    p = argparse.ArgumentParser(prog="observe", description=__doc__.splitlines()[0])
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--prog", default="acldt vcan shell", help="the name the summary line starts with")
    p.add_argument("command", nargs=argparse.REMAINDER)
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("give the command after --")
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _ignore)
    before = tx_packets(args.channel)
    try:
        rc = subprocess.call(command)
    except FileNotFoundError:
        print(f"{args.prog}: {command[0]}: command not found", file=sys.stderr)
        rc = 127
    except PermissionError:
        print(f"{args.prog}: {command[0]}: permission denied", file=sys.stderr)
        rc = 126
    after = tx_packets(args.channel)
    print(carried_line(args.prog, args.channel, before, after), file=sys.stderr, flush=True)
    return 128 - rc if rc < 0 else rc


if __name__ == "__main__":  # pragma: no cover - run by path in a guest
    sys.exit(main())
