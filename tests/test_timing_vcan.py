"""The timing regression suite on vcan, real-time half (docs/timing.md): a 30 s real-time run whose
cycle time, period jitter, sensor-to-command latency and overruns the flight software publishes and
the tuner collects, and an injected 15 ms cycle that must be counted as an overrun while the plant
holds the last command. The lockstep half (pairing frame by frame, the CPU hog) uses the lockstep
captures of tests/test_sil_vcan.py. One User-Mode Linux guest runs both real-time runs.
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import can
import pytest
from realtime_guard import check_real_time_held

from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.vcan import run_on_vcan
from bus_defs import dbc

ROOT = Path(__file__).resolve().parent.parent
BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()
pytestmark = [pytest.mark.vcan, pytest.mark.realtime, pytest.mark.slow,
              pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")]
TIMEOUT = 500
REPEAT = 6  # six back-to-back 5 s transients: 30 s of real time (docs/timing.md, TIME-3)
DELAY_CYCLE = 50  # early: even a run the loaded host makes diverge gets there


def _acldt(*args: str) -> str:
    return " ".join(shlex.quote(a) for a in (sys.executable, "-m", "acldt_opt.cli", *args))


@pytest.fixture(scope="module")
def realtime_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, dict]:
    d = tmp_path_factory.mktemp("timing")
    base = ("sil", "--case", "4", "--point", "final", "--mode", "realtime", "--json")
    cmd = (f"{_acldt(*base, '--repeat', str(REPEAT))} > {d / 'rt30.json'}; "
           f"{_acldt(*base, '--debug-delay-cycle', str(DELAY_CYCLE), '--candump', str(d / 'delay.log'))}"
           f" > {d / 'delay.json'}")
    run_on_vcan(["sh", "-c", cmd], cwd=ROOT, timeout=TIMEOUT, realtime=True)  # exit status: judged per test below
    return d, json.loads((d / "rt30.json").read_text()), json.loads((d / "delay.json").read_text())


def test_a_30_s_real_time_run_publishes_cycle_time_jitter_latency_and_overruns(realtime_runs) -> None:
    _, r, _ = realtime_runs
    t = r["timing"]
    print("30 s real time:", json.dumps(t))
    assert set(t) == {"exec_time_us", "latency_us", "period_us", "abs_jitter_us", "overruns"}
    assert t["exec_time_us"]["n"] > 0 and set(t["overruns"]) == {"fsw", "plant"}  # published and collected
    check_real_time_held(r)
    runs = r.get("runs", [r])  # (a single result when the first run already failed)
    assert r["valid"] and len(runs) == REPEAT and r["cycles"] == REPEAT * 500, runs
    assert all(run["valid"] and run["cycles"] == 500 for run in runs)
    n = REPEAT * 500
    assert t["exec_time_us"]["n"] >= 0.95 * n and t["latency_us"]["n"] >= 0.95 * n  # collected, every cycle
    assert t["period_us"]["n"] >= 0.95 * (n - REPEAT)
    # bounds for a shared 2-core host with the bench in a one-CPU guest: loose, but not vacuous
    assert 0 < t["exec_time_us"]["p50"] < 5_000  # a law step is well under a millisecond on an idle host
    assert t["exec_time_us"]["p50"] <= t["latency_us"]["p50"] < 8_000  # latency includes exec, under the deadline
    assert 9_000 < t["period_us"]["mean"] < 11_000  # absolute due times: no drift
    assert t["abs_jitter_us"]["p50"] < 3_000
    assert t["overruns"]["fsw"] <= 0.1 * n, t["overruns"]  # cycle slips: some, not a habit


def _by_cycle(log: Path) -> tuple[dict[int, float], dict[int, float], dict[int, int]]:
    """From a capture: ACT_CMD δc by CYCLE_ECHO (first one), TRUTH_5 δc applied by TRUTH_1 cycle,
    FSW_TLM_1 EXEC_TIME by cycle."""
    cmd: dict[int, float] = {}
    applied: dict[int, float] = {}
    exec_us: dict[int, int] = {}
    truth_k = None
    for m in can.LogReader(str(log)):
        name = dbc.frame_name(m.arbitration_id)
        if name not in ("ACT_CMD", "TRUTH_1", "TRUTH_5", "FSW_TLM_1"):
            continue
        v = dbc.decode(name, bytes(m.data))
        if name == "ACT_CMD":
            cmd.setdefault(int(v["CYCLE_ECHO"]), float(v["DELTA_C"]))
        elif name == "TRUTH_1":
            truth_k = int(v["CYCLE"])
        elif name == "TRUTH_5" and truth_k is not None:
            applied.setdefault(truth_k, float(v["DELTA_C_APPLIED"]))
        elif name == "FSW_TLM_1":
            exec_us.setdefault(int(v["CYCLE"]), int(v["EXEC_TIME"]))
    return cmd, applied, exec_us


def test_an_injected_15_ms_cycle_is_an_overrun_and_the_plant_holds_the_last_command(realtime_runs) -> None:
    d, _, r = realtime_runs
    k = DELAY_CYCLE
    cmd, applied, exec_us = _by_cycle(d / "delay.log")
    if k + 1 not in applied:
        check_real_time_held(r)  # fails, or skips on a truly overloaded host
        pytest.fail(f"the run ended at cycle {r['cycles']}, before the delayed cycle {k}")
    # detected and counted whatever the host's load
    assert exec_us[k] >= 15_000, exec_us.get(k)  # the delayed step, published in FSW_TLM_1
    assert r["timing"]["exec_time_us"]["max"] >= 15_000
    assert r["timing"]["overruns"]["fsw"] >= 1  # EXEC_TIME > T: counted (FSW_TLM_4, STATUS_FSW)
    assert r["node_faults"]["PLANT"]["STALE"] >= 1  # the plant saw a command miss its deadline
    check_real_time_held(r)  # (one late command is the test's own; a fifth of them is the host)
    # ... and held the last one that met its deadline: over cycle k it applied δc(k − 1) — or an older
    # one if the host also made k − 1 late — never δc(k); TRUTH_5 of k + 1 says so
    assert applied[k + 1] != cmd[k]
    assert applied[k + 1] in [cmd[j] for j in range(k - 3, k) if j in cmd], (applied[k + 1],
                                                                              [cmd.get(j) for j in range(k - 3, k + 1)])
    assert r["valid"] and r["cycles"] == 500
