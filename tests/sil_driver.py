"""Test driver for the vcan SIL tests: runs *on the bus* (inside the guest or on a host vcan).

``python tests/sil_driver.py SCENARIO OUT.json`` runs one scenario and writes what it saw to
OUT.json; the test (on the host) reads it. Scenarios:

* ``inject`` — ``acldt sil --case 4 --point final``; at cycle ≥ 100 four bad frames are injected
  with ``cansend``: wrong CRC, wrong DLC, a replayed SENSORS_IMU, an unknown identifier.
* ``kill`` — ``acldt sil --case 4 --point final``; at cycle ≥ 100 the plant process is killed
  (SIGKILL, by the pid of the sil process's child); times to FAULT and to the exit are measured.
* ``nack`` — the flight-software process alone; every refused upload, and the table CRC after.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.bench.tuner import TunerClient
from bus_defs import dbc
from bus_defs.config import BusConfig, enlarge_receive_buffer, open_bus
from flight_sw.params import PARAMS
from plant_sim.vehicle import default_vehicle

CHANNEL = "vcan0"


def _sil(*extra: str) -> subprocess.Popen:
    env = dict(os.environ, ACLDT_SIL_ON_BUS=CHANNEL)  # already on the bus: run here, no re-exec
    return subprocess.Popen([sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "4", "--point", "final",
                             "--json", *extra], stdout=subprocess.PIPE, text=True, env=env)


def _wait_cycle(bus, cycle: int, timeout: float = 120.0) -> bytes | None:
    """Wait for TRUTH_1 of ``cycle``; return the last SENSORS_IMU payload seen."""
    deadline = time.monotonic() + timeout
    imu = None
    rx = dbc.Receiver(None)
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.5)
        if msg is None:
            continue
        got = rx.check(msg)
        if got.name == "SENSORS_IMU":
            imu = bytes(msg.data)
        if got.name == "TRUTH_1" and got.accepted and int(got.values["CYCLE"]) >= cycle:
            return imu
    raise SystemExit(f"no TRUTH_1 of cycle {cycle} within {timeout} s")


def _children(pid: int) -> dict[int, bytes]:
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            if int(stat[stat.rfind(")") + 2:].split()[1]) == pid:
                out[int(entry.name)] = (entry / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
    return out


def _finish(proc: subprocess.Popen, timeout: float = 180.0) -> dict:
    out, _ = proc.communicate(timeout=timeout)
    return {"rc": proc.returncode, "sil": json.loads(out) if out.strip() else None}


def inject() -> dict:
    bus = open_bus(BusConfig(channel=CHANNEL))
    try:
        proc = _sil()
        imu = _wait_cycle(bus, 100)
        assert imu is not None
        imu_id = dbc.frame_id("SENSORS_IMU")
        corrupt = bytes([imu[0] ^ 0x5A]) + imu[1:]
        frames = [(imu_id, corrupt), (imu_id, imu[:4]), (imu_id, imu), (0x555, bytes.fromhex("0011223344556677"))]
        # sent from this process's socket at once: four `cansend` processes took longer than the rest
        # of the 500-cycle lockstep run in a loaded one-CPU guest, and frames after the run count nothing
        for arb, data in frames:
            bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        result = _finish(proc)
        result["injected"] = [f"{arb:03X}#{data.hex()}" for arb, data in frames]
        return result
    finally:
        bus.shutdown()


def _kill_once(bus) -> dict:
    truth_id = dbc.frame_id("TRUTH_1")
    # Only TRUTH_1 while the run is watched for its cycle 100: a reader that decodes every frame of a
    # lockstep run in the same one-CPU guest fell 400 cycles behind under load (CI), and its kill came
    # after the run had ended.
    bus.set_filters([{"can_id": truth_id, "can_mask": 0x7FF, "extended": False}])
    proc = _sil()
    _wait_cycle(bus, 1)
    children = _children(proc.pid)  # looked up before cycle 100: the kill follows the cycle at once
    plant = [p for p, cmd in children.items() if b"plant_sim" in cmd]
    fsw = [p for p, cmd in children.items() if b"flight_sw" in cmd]
    assert len(plant) == 1 and len(fsw) == 1, children
    _wait_cycle(bus, 100)
    t_kill = time.monotonic()
    try:
        os.kill(plant[0], signal.SIGKILL)
    except ProcessLookupError:  # the run ended (and its plant with it) before the kill
        return {"rc": _finish(proc)["rc"], "sil": None, "last_truth_cycle": 499}
    last_truth = 100  # the last cycle the plant flew: what is still queued tells
    while (msg := bus.recv(timeout=0.05)) is not None:
        if msg.arbitration_id == truth_id:
            last_truth = max(last_truth, int(dbc.decode("TRUTH_1", bytes(msg.data))["CYCLE"]))
    bus.set_filters(None)
    rx = dbc.Receiver(None)
    t_fault, stale, echoes = None, None, []
    while proc.poll() is None and time.monotonic() - t_kill < 120:
        msg = bus.recv(timeout=0.2)
        if msg is None:
            continue
        got = rx.check(msg)
        if got.name == "ACT_CMD" and got.values is not None:
            echoes.append(int(got.values["CYCLE_ECHO"]))
        if got.name == "STATUS_FSW" and got.accepted and int(got.values["FSW_MODE"]) == 2 and t_fault is None:
            t_fault = time.monotonic() - t_kill
        if got.name == "FAULTS_FSW" and got.accepted and t_fault is not None and stale is None:
            stale = int(got.values["STALE"])
    result = _finish(proc)
    result.update(t_fault=t_fault, t_exit=time.monotonic() - t_kill, stale=stale, last_truth_cycle=last_truth,
                  last_command_sent=echoes.count(max(echoes)) if echoes else 0,
                  fsw_left=Path(f"/proc/{fsw[0]}").exists())
    return result


def kill(attempts: int = 3) -> dict:
    """The plant killed in the run; a kill that came after the run's last cycle (the plant flew all
    500: nothing was tested) is tried again, up to ``attempts`` times, and the tries are reported."""
    bus = open_bus(BusConfig(channel=CHANNEL))
    enlarge_receive_buffer(bus)
    try:
        for attempt in range(1, attempts + 1):
            result = _kill_once(bus)
            result["attempt"] = attempt
            if result["last_truth_cycle"] < 499:
                break
        return result
    finally:
        bus.shutdown()


def nack() -> dict:
    case = get_case(4)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("final").params, pm)
    values = [getattr(table, p.name) for p in PARAMS]
    crc = dbc.param_table_crc(values)
    fsw = subprocess.Popen([sys.executable, "-m", "flight_sw"], start_new_session=True)
    bus = open_bus(BusConfig(channel=CHANNEL))
    out: dict = {}
    try:
        c = TunerClient(bus)
        if c.wait_for("STATUS_FSW", 60) is None:
            raise SystemExit("no flight software")
        good = c.upload(table)
        out["good_crc"] = good == crc
        c.new_transaction()
        out["out_of_range"] = c.set_param(0, 1e6, strict=False)  # past the DBC range: not strict
        out["nan"] = c.set_param(1, float("nan"))
        out["inf"] = c.set_param(2, float("inf"), strict=False)
        c.new_transaction()
        other = table.replace(k_f=2.5)
        vals = [getattr(other, p.name) for p in PARAMS]
        for p, v in zip(PARAMS[:-1], vals[:-1], strict=True):
            c.set_param(p.index, v)
        out["incomplete"] = c.commit(vals)[0]
        c.set_param(PARAMS[-1].index, vals[-1])
        out["unauthenticated"] = c.commit(vals, mac=0)[0]
        out["stale_freshness"] = c.commit(vals, freshness=1)[0]
        out["rollback"] = c.commit(vals, version=1)[0]
        c.sim_ctrl("START")
        time.sleep(0.2)
        out["set_while_running"] = c.set_param(0, 2.0)
        out["commit_while_running"] = c.commit(vals)[0]
        c.sim_ctrl("STOP")
        got = c.wait_for("STATUS_FSW", 10)
        out["active_crc_after"] = int(got.values["PARAM_CRC"]) if got else None
        out["expected_crc"] = crc
        return out
    finally:
        bus.shutdown()
        os.killpg(fsw.pid, signal.SIGTERM)
        fsw.wait(timeout=30)
        out["fsw_exit"] = fsw.returncode


if __name__ == "__main__":
    scenario, path = sys.argv[1], sys.argv[2]
    result = {"inject": inject, "kill": kill, "nack": nack}[scenario]()
    Path(path).write_text(json.dumps(result, indent=2))
