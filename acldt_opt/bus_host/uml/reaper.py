"""The guest's reaper: a tiny process that outlives its launcher to leave nothing behind.

:class:`Reaper` runs :func:`main` (``python -c …reaper.main FOLDER``) in its own session, reading a pipe whose
other end only the launcher holds. The launcher writes the guest's process-group id once the guest
runs, and ``done`` after its own clean-up. If the pipe closes without ``done`` — the launcher was
killed, whatever killed it, SIGKILL included — the reaper SIGKILLs that process group (only if it is
still a ``linux.uml`` of this folder) and removes the folder. Requirement VCAN-11 (docs/vcan.md).

A shared guest started with ``persist=False`` (:mod:`acldt_opt.bus_host.uml.shared_guest`) is tied to its starter
the same way, with its umid: the reaper kills only processes of that umid and removes the shared guest's
state folder only while its ``bench.json`` still names that umid (a newer shared guest there is left alone).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["Reaper", "group_members", "main", "start"]


def group_members(pgid: int) -> list[int]:
    """Live (non-zombie) processes of process group ``pgid``."""
    out = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        with contextlib.suppress(OSError, ValueError, IndexError):
            stat = Path(entry.path, "stat").read_text()
            fields = stat[stat.rfind(")") + 2:].split()
            if fields[0] != "Z" and int(fields[2]) == pgid:
                out.append(int(entry.name))
    return out


def _is_our_guest(pgid: int, folder: Path, umid: str | None = None) -> bool:
    try:
        cmdline = Path(f"/proc/{pgid}/cmdline").read_bytes()
    except OSError:
        return False
    if umid is not None:
        return f"umid={umid}".encode() in cmdline.split(b"\0")
    return b"linux" in cmdline and str(folder).encode() in cmdline


def _still_ours(folder: Path, umid: str | None) -> bool:
    """One-shot folders are always ours; a shared guest's only while its bench.json names our umid."""
    if umid is None:
        return True
    try:
        return json.loads((folder / "bench.json").read_text()).get("umid") == umid
    except (OSError, ValueError, AttributeError):
        return False


class Reaper:
    """The launcher's end of the pipe."""

    def __init__(self, folder: Path, umid: str | None = None) -> None:
        read, self._write = os.pipe()
        code = "import sys; from acldt_opt.bus_host.uml.reaper import main; sys.exit(main(sys.argv[1:]))"
        extra = [] if umid is None else [umid]
        self.proc = subprocess.Popen([sys.executable, "-c", code, str(folder), *extra], stdin=read,
                                     stdout=subprocess.DEVNULL, start_new_session=True,
                                     env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
        os.close(read)

    def guest_started(self, pgid: int) -> None:
        os.write(self._write, f"{pgid}\n".encode())

    def done(self) -> None:
        """The launcher cleaned up itself: the reaper exits without touching anything."""
        with contextlib.suppress(OSError):
            os.write(self._write, b"done\n")
            os.close(self._write)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5)


def start(folder: Path) -> Reaper:
    return Reaper(folder)


def main(argv: list[str]) -> int:
    folder = Path(argv[0])
    umid = argv[1] if len(argv) > 1 else None
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # only the pipe ends it
        signal.signal(sig, signal.SIG_IGN)
    pgid: int | None = None
    data = b""
    while chunk := os.read(0, 4096):
        data += chunk
    lines = data.decode(errors="replace").split()
    if lines and lines[-1] == "done":
        return 0
    pgid = next((int(x) for x in reversed(lines) if x.isdigit()), None)
    if pgid is not None and _is_our_guest(pgid, folder, umid):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pgid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while group_members(pgid) and time.monotonic() < deadline:
            time.sleep(0.05)
    if _still_ours(folder, umid):
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
