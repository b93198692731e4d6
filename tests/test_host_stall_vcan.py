"""Whose fault a late real-time run was, measured on the host (docs/timing.md TIME-11, TIME-12): a
real-time ``acldt sil`` boots its guest under SCHED_FIFO on the host, pinned to one CPU; a host
process of higher real-time priority on that CPU stalls the guest for half a second during the run.
The run is invalid and its reason says the host stalled the guest, with the figures the host timeline
measured. (The other cause, the bench's own stall with the host's CPU given, is
tests/test_fuzz_vcan.py's 400 ms busy wait of the flight software.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.host_watch import HOST_PRIORITY, HostScheduling

ROOT = Path(__file__).resolve().parent.parent
BUS_AVAILABLE = not vcan.native_vcan_available() and uml.uml_available()
pytestmark = [pytest.mark.vcan, pytest.mark.realtime, pytest.mark.slow,
              pytest.mark.skipif(not BUS_AVAILABLE, reason="needs a User-Mode Linux guest (the stall is the host's)"),
              pytest.mark.skipif(os.geteuid() != 0, reason="needs SCHED_FIFO on the host (root)")]
STALL_S = 0.5  # 50 cycles: twice the 25 late commands a 5 s run may have


def test_a_host_stall_of_the_guest_makes_the_run_invalid_and_is_named_the_hosts(tmp_path: Path) -> None:
    cpu = HostScheduling().target_cpu()
    hog = [sys.executable, "-c", f"import time\nt=time.monotonic()\nwhile time.monotonic()-t<{STALL_S}: pass"]
    sil = subprocess.Popen([sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "4", "--point", "final",
                            "--mode", "realtime", "--json"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stalled = threading.Event()
    err: list[str] = []

    def watch() -> None:  # at the first run's cycle 100: the hog, above the guest, on the guest's CPU
        assert sil.stderr is not None
        for line in sil.stderr:
            err.append(line)
            if "cycle 100" in line and not stalled.is_set():
                stalled.set()
                subprocess.run(["chrt", "-f", str(HOST_PRIORITY + 10), "taskset", "-c", str(cpu), *hog], check=True)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    assert sil.stdout is not None
    out = sil.stdout.read()
    sil.wait(timeout=600)
    t.join(timeout=10)
    assert stalled.is_set(), "".join(err[-20:])
    r = json.loads(out)
    assert not r["valid"] and r["reason"].startswith("timing did not hold"), r["reason"]
    assert "cause: the host's: it stalled the guest" in r["reason"], r["reason"]
    host = r["host"]
    assert host["measured"] and host["scheduling"] == f"SCHED_FIFO {HOST_PRIORITY} on CPU {cpu}", host
    # the guest lost about the hog's half second: a wait is booked when it ends (schedstat), so in one window
    assert 0.8 * 1e3 * STALL_S <= host["worst_window_ms"] <= host["guest_wait_ms"], host
