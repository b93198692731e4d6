"""Finding this test session's User-Mode Linux guests, and waiting for a condition (shared by the
vcan tests: tests/test_vcan.py, tests/test_vcan_bench.py)."""

from __future__ import annotations

import os
import time
from pathlib import Path


def live_guests(tag: bytes) -> list[int]:
    """PIDs of live (non-zombie) processes whose command line contains ``tag`` (a guest's
    ``umid=…`` or ``uml_dir=…`` argument)."""
    pids = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            cmdline = Path(entry.path, "cmdline").read_bytes()
            stat = Path(entry.path, "stat").read_text()
        except OSError:
            continue
        if tag in cmdline and stat[stat.rfind(")") + 2] != "Z":
            pids.append(int(entry.name))
    return pids


def wait_until(predicate, seconds: float) -> bool:
    """Poll ``predicate`` every 50 ms for up to ``seconds``; its last value."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()
