"""The SIL bench on a real SocketCAN vcan (host kernel, or one User-Mode Linux guest per test).

Each test is one :func:`acldt_opt.bus_host.vcan.run_on_vcan` call: the processes, candump, cansend and the
driver all run on the same bus. Requirements: docs/plant_process.md, docs/fsw_process.md.
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import can
import pytest
from conftest import CYCLIC_10MS
from realtime_guard import check_real_time_held

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.analysis.kernel_transient import simulate_compiled
from acldt_opt.analysis.transient import TransientConfig
from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.vcan import run_on_vcan
from bus_defs import dbc
from plant_sim.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parent.parent
DRIVER = Path(__file__).resolve().parent / "sil_driver.py"
BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()
pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")]
TIMEOUT = 400  # whole guest run; generous for a loaded shared machine
HEARTBEATS = {dbc.frame_id(n) for n in dbc.frame_names() if n.startswith(("STATUS_", "FAULTS_", "SEC_STATUS"))}
#: Frames that carry a freshness value or a MAC bound to one (every authenticator: the commit's, the
#: run's START): different in every run by design (docs/security.md)
FRESH = {dbc.frame_id(n) for n in ("PARAM_COMMIT", "SIM_CTRL_FV",
                                   *(a for a in dbc.frame_names() if a.endswith("_AUTH")))}


def _in_process_wire(n: int = 4, point: str = "final", backend: str = "float64") -> float:
    """This test process's own in-process wire Max α (deg) of case ``n`` at ``point`` with ``backend``'s law."""
    case = get_case(n)
    pm = case_plant(case, load_vehicle())  # read now, not the session's cached vehicle
    table = fsw_table(case, case.point(point).params, pm)
    return float(simulate_compiled(pm, table, TransientConfig(wire=True, backend=backend)).max_alpha_deg[0])


def _acldt(*args: str) -> str:
    return " ".join(shlex.quote(a) for a in (sys.executable, "-m", "acldt_opt.cli", *args))


def _frames(log: Path) -> list[can.Message]:
    return list(can.LogReader(str(log)))


def _scenario(name: str, tmp_path: Path) -> dict:
    out = tmp_path / f"{name}.json"
    rc = run_on_vcan([sys.executable, str(DRIVER), name, str(out)], cwd=ROOT, timeout=TIMEOUT)
    assert rc == 0, f"driver {name} exited {rc}"
    return json.loads(out.read_text())


#: a busy loop beside the bench in the same (one-CPU) guest; its user CPU ticks are kept to prove it ran
HOG = "sh -c 'while :; do :; done' & hog=$!; "
HOG_END = "; awk '{print $14}' /proc/$hog/stat > {ticks}; kill $hog"


@pytest.fixture(scope="module")
def two_lockstep_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    """In one guest: `acldt sil --case 4 --point final --json --candump` twice with the default (fixed)
    law, the second with a CPU hog running beside it, then once with ``--backend float64``."""
    d = tmp_path_factory.mktemp("sil")
    runs = []
    for i, extra in ((1, ()), (2, ()), (3, ("--backend", "float64"))):
        sil = _acldt("sil", "--case", "4", "--point", "final", "--json", "--candump", str(d / f"{i}.log"), *extra)
        line = f"{sil} > {d / f'{i}.json'}; echo $? > {d / f'{i}.rc'}"
        runs.append(HOG + line + HOG_END.replace("{ticks}", str(d / "hog.ticks")) if i == 2 else line)
    assert run_on_vcan(["sh", "-c", "; ".join(runs)], cwd=ROOT, timeout=TIMEOUT) == 0
    results = []
    for i in (1, 2, 3):
        assert (d / f"{i}.rc").read_text().strip() == "0", (d / f"{i}.json").read_text()
        results.append(json.loads((d / f"{i}.json").read_text()))
    return d, results


def test_lockstep_through_the_bus_equals_the_in_process_wire_evaluator_to_the_last_bit(two_lockstep_runs) -> None:
    _, results = two_lockstep_runs
    assert [r["backend"] for r in results] == ["fixed", "fixed", "float64"]
    for r in results:
        assert r["valid"] and r["cycles"] == 500
        # acldt sil's own in-process wire evaluation, with the process's law (same vehicle file, same moment)
        assert r["max_alpha_deg_hex"] == float.hex(r["in_process_wire_max_alpha_deg"])
        assert r["bit_exact"] is True
    assert results[0]["max_alpha_deg_hex"] != results[2]["max_alpha_deg_hex"], "the two laws differ"
    assert results[0]["saturation"] == results[2]["saturation"] == {"total": 0, "first": "NONE", "signals": []}
    if results[2]["in_process_wire_max_alpha_deg"] == _in_process_wire():
        # ... and this test process's own float64 one (unless other engineers changed the vehicle data meanwhile)
        assert results[2]["max_alpha_deg_hex"] == float.hex(_in_process_wire())


def _lockstep_events(log: Path) -> list[tuple[str, int]]:
    """(frame, cycle) of every SENSORS_IMU, SENSORS_NOZ and ACT_CMD of a capture, in bus order."""
    out = []
    for m in _frames(log):
        name = dbc.frame_name(m.arbitration_id)
        if name in ("SENSORS_IMU", "SENSORS_NOZ", "ACT_CMD"):
            v = dbc.decode(name, bytes(m.data))
            out.append((name, int(v["CYCLE_ECHO" if name == "ACT_CMD" else "CYCLE"])))
    return out


def test_lockstep_every_act_cmd_answers_the_sensors_of_its_cycle_none_missed_or_doubled(two_lockstep_runs) -> None:
    d, _ = two_lockstep_runs
    expected = [(name, k) for k in range(500) for name in ("SENSORS_IMU", "SENSORS_NOZ", "ACT_CMD")]
    for i in (1, 2):  # run 2 with the CPU hog
        events = _lockstep_events(d / f"{i}.log")
        first_bad = next((j for j, (a, b) in enumerate(zip(events, expected, strict=False)) if a != b), None)
        assert first_bad is None and len(events) == len(expected), (
            f"run {i}: frame {first_bad}: {events[first_bad - 3:first_bad + 3] if first_bad else len(events)}")
    assert int((d / "hog.ticks").read_text()) > 100, "the CPU hog did not get a second of CPU"


def test_lockstep_is_deterministic_frame_for_frame(two_lockstep_runs) -> None:
    """Run 2 had a CPU hog beside it: the frames are the same all the same."""
    d, _ = two_lockstep_runs
    runs = []
    end_id = dbc.frame_id("SIM_RESULT")
    for i in (1, 2):
        # Heartbeats fill idle wall-clock time (their number before START varies): left out; and the
        # run ends with SIM_RESULT (what follows is the STOP handshake, timed by the wall clock).
        # Frames carrying a freshness value: the same frames at the same places, their bytes differ.
        frames = [(m.arbitration_id, None if m.arbitration_id in FRESH else bytes(m.data))
                  for m in _frames(d / f"{i}.log") if m.arbitration_id not in HEARTBEATS]
        ids = [f[0] for f in frames]
        assert end_id in ids, f"run {i}: the capture has no SIM_RESULT"
        runs.append(frames[:ids.index(end_id) + 1])
    assert len(runs[0]) > 8000
    assert runs[0] == runs[1]


def test_candump_decodes_with_our_dbc_and_every_cyclic_frame_appears_500_times_with_continuous_counters(
        two_lockstep_runs) -> None:
    d, _ = two_lockstep_runs
    db = dbc.load_db()
    counts: dict[str, int] = {}
    counters: dict[str, list[int]] = {}
    for m in _frames(d / "1.log"):
        msg = db.get_message_by_frame_id(m.arbitration_id)
        decoded = msg.decode(bytes(m.data), decode_choices=False)  # every frame decodes with cantools
        if counts.get("SIM_RESULT"):
            continue  # the run is over; STOP asks the plant for its result again (decoded, not counted)
        counts[msg.name] = counts.get(msg.name, 0) + 1
        counters.setdefault(msg.name, []).append(int(decoded["E2E_CTR"]) if "E2E_CTR" in decoded else -1)
        if "E2E_CTR" in decoded:
            assert dbc.e2e.verify_crc(bytes(m.data), dbc.e2e.data_id_of(msg))
    for name in CYCLIC_10MS:
        assert counts[name] == 500, name
        seq = counters[name]
        assert all((b - a) % 16 == 1 for a, b in zip(seq, seq[1:], strict=False)), f"{name} counter not continuous"
    assert counts["SIM_MAX_ALPHA"] == counts["SIM_RESULT"] == 1


def test_injected_bad_frames_are_counted_and_ignored_and_the_run_gives_the_same_max_alpha(tmp_path: Path) -> None:
    r = _scenario("inject", tmp_path)
    sil = r["sil"]
    assert r["rc"] == 0 and sil["valid"], sil
    assert sil["max_alpha_deg_hex"] == float.hex(sil["in_process_wire_max_alpha_deg"])  # same Max α
    fsw = sil["node_faults"]["FSW"]
    assert fsw["CRC_ERR"] == 1 and fsw["WRONG_DLC"] == 1, fsw
    assert fsw["UNKNOWN_ID"] == 0 and sil["node_faults"]["PLANT"]["UNKNOWN_ID"] == 0  # dropped by the kernel filter
    assert fsw["STALE"] >= 1 and fsw["CTR_ERR"] == 0, fsw  # the replay: refused by the cycle gate, no E2E harm


def test_killing_the_plant_faults_the_fsw_in_bounded_cycles_and_sil_exits_non_zero(tmp_path: Path) -> None:
    r = _scenario("kill", tmp_path)
    assert r["last_truth_cycle"] < 499, f"the kill came after the run's last cycle in {r['attempt']} tries"
    assert r["rc"] == 1 and r["sil"] is not None and not r["sil"]["valid"]
    assert r["sil"]["reason"].startswith("flight software in FAULT")
    hold = 5  # FswConfig.hold_cycles; lockstep watchdog 2 s per missed cycle
    assert r["stale"] == hold + 1
    assert 1 <= r["last_command_sent"] <= hold + 1  # the last command, then held once per missed cycle
    assert r["t_fault"] is not None and r["t_fault"] < 30
    assert r["t_exit"] < 60
    assert r["fsw_left"] is False  # no orphan


def test_parameter_uploads_are_nacked_with_their_reasons_on_the_process(tmp_path: Path) -> None:
    r = _scenario("nack", tmp_path)
    assert r["good_crc"] is True
    assert r["out_of_range"] == "OUT_OF_RANGE"
    assert r["nan"] == r["inf"] == "NOT_FINITE"
    assert r["incomplete"] == "INCOMPLETE_TABLE"
    assert r["unauthenticated"] == "NOT_AUTHENTICATED"
    assert r["stale_freshness"] == "STALE_FRESHNESS"
    assert r["rollback"] == "ROLLBACK"
    assert r["set_while_running"] == r["commit_while_running"] == "NOT_IN_STANDBY"
    assert r["active_crc_after"] == r["expected_crc"]
    assert r["fsw_exit"] == 0


@pytest.mark.realtime
def test_realtime_run_completes_and_reports_its_timing(tmp_path: Path) -> None:
    out = tmp_path / "rt.json"
    cmd = _acldt("sil", "--case", "4", "--point", "final", "--mode", "realtime", "--json") + f" > {out}"
    rc = run_on_vcan(["sh", "-c", cmd], cwd=ROOT, timeout=TIMEOUT, realtime=True)
    r = json.loads(out.read_text())
    # the timing statistics are reported whatever happened
    t = r["timing"]
    assert set(t) >= {"exec_time_us", "latency_us", "period_us", "abs_jitter_us", "overruns"}
    assert set(t["overruns"]) == {"fsw", "plant"}
    assert t["exec_time_us"]["max"] > 0
    load = r["load"]  # what the run saw of the load, whatever happened (docs/timing.md)
    assert {"bus_frames_per_s", "late_commands", "late_allowed", "faults_grown", "tuner_cpu_s"} <= set(load)
    assert load["bus_frames_per_s"] > 0 and load["late_commands"] <= r["node_faults"]["PLANT"]["STALE"]
    if load["late_commands"] > load["late_allowed"]:
        # A command later than the frame deadline is held for a whole cycle: the result is no longer
        # the design's, and the run says so (invalid, with the load in its reason)
        assert not r["valid"] and "commands late" in r["reason"] and "bus load" in r["reason"], r["reason"]
    # Mostly late fails the test, unless the host was truly overloaded (tests/realtime_guard.py, docs/timing.md)
    check_real_time_held(r)
    assert rc == 0 and r["valid"] and r["cycles"] == 500, r
    assert t["period_us"]["n"] >= 400
    assert 8_000 < t["period_us"]["mean"] < 12_000  # absolute due times: no drift (wide bounds: shared CI)
    # the loop is the same; only a late command (one held cycle) could change the result slightly
    assert r["max_alpha_deg"] == pytest.approx(_in_process_wire(), rel=0.1)
