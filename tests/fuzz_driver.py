"""Attack driver for tests/test_fuzz_vcan.py: runs *on the bus* (inside the guest or on a host vcan).

``python tests/fuzz_driver.py SCENARIO OUT.json``. Scenarios (docs/security.md, SEC-6 and SEC-3/4/5):

* ``fuzz`` — the flight-software and plant processes, a table uploaded; then ``FUZZ_FRAMES``
  (default 100 000) frames at ``FUZZ_RATE`` frames/s (default 2 000): random 11-bit identifiers,
  random 29-bit identifiers, the DBC's own identifiers with random payloads, with a wrong DLC, as
  remote frames, and replays (of the recorded upload and of captured traffic). Afterwards the nodes
  must still answer, the active table CRC must be the uploaded one, a new authenticated upload must
  work, and the exact counters each process prints at its clean stop must account for what was
  injected (wrong DLC and bad CRC on the identifiers it receives; nothing for unknown, 29-bit or
  remote frames, which its kernel filter drops).
* ``flood`` — ``acldt sil --case 4 --point final`` (lockstep) while a flood at the sender's
  maximum rate of unknown identifiers, every identifier the nodes receive (run control included)
  with random payloads, and replays of captured traffic runs; the run must be valid and bit-exact.
* ``rtflood`` — the same flood during a real-time run (``--mode realtime``), after one real-time
  run without it in the same guest (``quiet``): the flooded run must stay valid or end reporting the
  load it saw (docs/security.md SEC-11).
* ``forge`` — the issue's forger (docs/security.md SEC-24): ``acldt sil`` in ``FORGE_MODE`` (lockstep or
  realtime) while a sender that knows the DBC but not the key forges each frame of ``FORGE_FRAMES`` (SENSORS_IMU: θm
  + ``FORGE_BIAS_DEG``; ACT_CMD: δc + the bias) with a valid CRC and the next E2E counter, for the
  cycle about to come, sent the moment the previous step's frame is seen (ACT_AUTH of cycle k for the
  sensors of k+1; SENSORS_AUTH of k for the command of k), so that it arrives before the genuine frame;
  or (``STATUS_PLANT``) follows every STATUS_PLANT with a copy saying LATE_CMDS = 0, while
  ``FORGE_SIL_ARGS`` (e.g. a 400 ms stall of the flight software) makes commands late.
* ``measureforge`` — the same forger during ``acldt measure --case 4 --point final`` (lockstep,
  docs/security.md SEC-25): on each SENSORS_AUTH of cycle k it sends the cycle's FSW_TLM_1, FSW_TLM_MEAS
  (e and r + ``FORGE_BIAS_DEG``) and ACT_CMD (δc + the bias), ahead of the flight software's.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.bench.tuner import TunerClient
from bus_defs import dbc
from bus_defs.config import BusConfig, open_bus
from bus_defs.database import frame_info
from flight_sw.params import PARAMS
from plant_sim.vehicle import default_vehicle

CHANNEL = "vcan0"
DBC_IDS = {dbc.frame_id(n): n for n in dbc.frame_names()}


def _table(k_f: float | None = None):
    case = get_case(4)
    pm = case_plant(case, default_vehicle())
    t = fsw_table(case, case.point("final").params, pm)
    return t if k_f is None else t.replace(k_f=k_f)


def _unknown_id(rng: random.Random) -> int:
    while (fid := rng.randrange(0x800)) in DBC_IDS:
        pass
    return fid


class Injector:
    """Sends frames at a rate (0: as fast as the socket takes them), retrying a full queue."""

    def __init__(self, rate: float) -> None:
        self.bus = open_bus(BusConfig(channel=CHANNEL))
        self.rate = rate
        self.sent = 0
        self.retries = 0
        self.t0 = time.monotonic()

    def send(self, msg: can.Message) -> None:
        while True:
            try:
                self.bus.send(msg, timeout=1.0)
                break
            except can.CanError:
                self.retries += 1
                time.sleep(0.001)
        self.sent += 1
        if self.rate and self.sent % 20 == 0:
            ahead = self.sent / self.rate - (time.monotonic() - self.t0)
            if ahead > 0:
                time.sleep(ahead)

    def close(self) -> None:
        self.bus.shutdown()


def _start(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args], stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _stop(proc: subprocess.Popen) -> tuple[int, dict | None, str]:
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    m = re.search(r"receive counters (\{.*\})", err)
    return proc.returncode, json.loads(m.group(1)) if m else None, err[-2000:]


def fuzz() -> dict:
    n = int(os.environ.get("FUZZ_FRAMES", "100000"))
    rate = float(os.environ.get("FUZZ_RATE", "2000"))
    rng = random.Random(int(os.environ.get("FUZZ_SEED", "20261215")))
    fsw, plant = _start("flight_sw"), _start("plant_sim")
    bus = open_bus(BusConfig(channel=CHANNEL))
    out: dict = {"frames": n, "rate_asked": rate}
    try:
        tuner = TunerClient(bus)
        recorded: list[can.Message] = []
        send = tuner.bus.send

        def tap(msg: can.Message, timeout=None) -> None:
            recorded.append(can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=False))
            send(msg)

        tuner.bus.send = tap  # type: ignore[method-assign]
        tuner.wait_nodes()
        crc = tuner.upload(_table())
        out["crc_before"] = crc
        captured: list[can.Message] = []  # genuine traffic to replay (heartbeats and answers)
        while (m := bus.recv(timeout=0.3)) is not None and len(captured) < 200:
            captured.append(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))
        replayable = recorded + captured
        expected = {node: {"wrong_dlc": 0, "crc": 0} for node in ("FSW", "PLANT")}
        kinds: dict[str, int] = {}
        inj = Injector(rate)
        stop_drain = threading.Event()

        def drain() -> None:  # keep the tuner's socket from overflowing; count what it hears
            while not stop_drain.is_set():
                bus.recv(timeout=0.1)

        drainer = threading.Thread(target=drain, daemon=True)
        drainer.start()
        ids = sorted(DBC_IDS)
        for _ in range(n):
            r = rng.random()
            if r < 0.20:
                kind, msg = "unknown_11bit", can.Message(arbitration_id=_unknown_id(rng), is_extended_id=False,
                                                         data=rng.randbytes(rng.randrange(9)))
            elif r < 0.35:
                kind, msg = "extended_29bit", can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True,
                                                          data=rng.randbytes(8))
            elif r < 0.75:
                kind, msg = "dbc_random_payload", can.Message(arbitration_id=rng.choice(ids), is_extended_id=False,
                                                              data=rng.randbytes(8))
            elif r < 0.85:
                kind, msg = "dbc_wrong_dlc", can.Message(arbitration_id=rng.choice(ids), is_extended_id=False,
                                                         data=rng.randbytes(rng.randrange(8)))
            elif r < 0.92:
                kind, msg = "dbc_remote", can.Message(arbitration_id=rng.choice(ids), is_extended_id=False,
                                                      is_remote_frame=True, dlc=8)
            else:
                kind, msg = "replay", rng.choice(replayable)
            kinds[kind] = kinds.get(kind, 0) + 1
            name = DBC_IDS.get(msg.arbitration_id) if not msg.is_extended_id else None
            if name is not None and not msg.is_remote_frame:
                info = frame_info(name)
                for node in expected:
                    if node in info.message.receivers:
                        if len(msg.data) != 8:
                            expected[node]["wrong_dlc"] += 1
                        elif info.data_id is not None and not dbc.e2e.verify_crc(bytes(msg.data), info.data_id):
                            expected[node]["crc"] += 1
            inj.send(msg)
        out["inject_s"] = time.monotonic() - inj.t0
        out["rate_achieved"] = inj.sent / out["inject_s"]
        out["send_retries"] = inj.retries
        out["kinds"] = kinds
        out["expected"] = expected
        inj.close()
        stop_drain.set()
        drainer.join(5)
        time.sleep(1.0)  # let the nodes drain their queues
        # the nodes still answer, the table is the uploaded one, and a new authenticated upload works
        tuner.fsw_freshness = None  # learn the counters again (random commits may have been tried)
        tuner.sim_ctrl("RESET")
        got = tuner.wait_for("STATUS_FSW", 10)
        out["fsw_alive"] = got is not None
        out["crc_after"] = int(got.values["PARAM_CRC"]) if got else None
        out["plant_alive"] = tuner.wait_for("STATUS_PLANT", 10) is not None
        out["upload_after"] = tuner.upload(_table(k_f=2.5)) == dbc.param_table_crc(
            [getattr(_table(k_f=2.5), p.name) for p in PARAMS])
    finally:
        bus.shutdown()
        out["fsw_exit"], out["fsw_counters"], out["fsw_err"] = _stop(fsw)
        out["plant_exit"], out["plant_counters"], out["plant_err"] = _stop(plant)
    return out


def _sil_argv(*extra: str) -> list[str]:
    return [sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "4", "--point", "final", "--json", "--quiet",
            *extra]


def rtflood() -> dict:
    env = dict(os.environ, ACLDT_SIL_ON_BUS=CHANNEL)
    # --watch-bus: the tuner hears every DBC frame (not only what a lean run consumes), so that what the
    # interface counted beyond it is the flood's unknown identifiers the kernel filters dropped
    rt = ("--mode", "realtime", "--watch-bus")
    quiet = subprocess.run(_sil_argv(*rt), stdout=subprocess.PIPE, text=True, env=env, check=False)
    return {"quiet": json.loads(quiet.stdout) if quiet.stdout.strip() else None, **flood(*rt)}


def flood(*extra: str) -> dict:
    env = dict(os.environ, ACLDT_SIL_ON_BUS=CHANNEL)
    watch = open_bus(BusConfig(channel=CHANNEL))
    proc = subprocess.Popen(_sil_argv(*extra), stdout=subprocess.PIPE, text=True, env=env)
    rng = random.Random(7)
    cyclic = {dbc.frame_id(n) for n in dbc.frame_names() if dbc.cycle_time(n) == 0.010
              or n.startswith(("SIM_", "PARAM_"))}  # what is replayed: cyclic and run-control traffic
    # every identifier the two nodes receive, the run-control frames included (the tuner's own
    # heartbeat and telemetry inputs are E2E only: docs/security.md, limits)
    targets = sorted(i for i, n in DBC_IDS.items() if {"FSW", "PLANT"} & set(frame_info(n).message.receivers))
    captured: list[can.Message] = []
    out: dict = {}
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # wait for the run's first cycle (TRUTH_1)
            m = watch.recv(timeout=0.5)
            if m is not None and m.arbitration_id in cyclic:
                captured.append(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))
            if m is not None and m.arbitration_id == dbc.frame_id("TRUTH_1"):
                break
        inj = Injector(0.0)  # as fast as the socket takes them
        kinds: dict[str, int] = {}
        while proc.poll() is None:
            while (m := watch.recv(timeout=0)) is not None:  # keep capturing the genuine traffic
                if m.arbitration_id in cyclic:
                    captured.append(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data),
                                                is_extended_id=False))
            r = rng.random()
            if r < 0.4:
                kind, msg = "unknown", can.Message(arbitration_id=_unknown_id(rng), data=rng.randbytes(8),
                                                   is_extended_id=False)
            elif r < 0.7:
                kind, msg = "dbc_random_payload", can.Message(arbitration_id=rng.choice(targets),
                                                              data=rng.randbytes(8), is_extended_id=False)
            else:
                kind, msg = "replay", rng.choice(captured[-400:])
            kinds[kind] = kinds.get(kind, 0) + 1
            inj.send(msg)
        out["flood_s"] = time.monotonic() - inj.t0
        out["sent"] = inj.sent
        out["rate"] = inj.sent / out["flood_s"]
        out["kinds"] = kinds
        inj.close()
        stdout, _ = proc.communicate(timeout=60)
        out["rc"] = proc.returncode
        out["sil"] = json.loads(stdout) if stdout.strip() else None
    finally:
        watch.shutdown()
        if proc.poll() is None:
            proc.kill()
    return out


def forge() -> dict:
    """Each frame of ``FORGE_FRAMES`` (comma-separated) forged in a run of its own, in one guest."""
    return {frame: _forge(frame) for frame in os.environ.get("FORGE_FRAMES", "SENSORS_IMU").split(",")}


def _forge(frame: str) -> dict:
    mode = os.environ.get("FORGE_MODE", "lockstep")
    bias = _bias()
    extra = tuple(os.environ.get("FORGE_SIL_ARGS", "").split())
    if frame == "STATUS_PLANT":  # every heartbeat followed by one that says no command was late
        trigger, echo, forgers = "STATUS_PLANT", "CYCLE", {frame: lambda v, k: {**v, "LATE_CMDS": 0, "OVERRUNS": 0}}
    elif frame == "SENSORS_IMU":  # the sensors of k + 1 when the command of k is seen
        trigger, echo, forgers = "ACT_AUTH", "CYCLE_ECHO", {frame: lambda v, k: {
            **v, "CYCLE": (k + 1) % 65536, "THETA_M": float(v["THETA_M"]) + bias}}
    else:  # the command of k when the sensors of k are seen
        trigger, echo, forgers = "SENSORS_AUTH", "CYCLE", {frame: lambda v, k: {
            **v, "CYCLE_ECHO": k % 65536, "DELTA_C": float(v["DELTA_C"]) + bias}}
    sent, rc, out = _race(_sil_argv("--mode", mode, *extra), trigger, echo, forgers)
    return {"mode": mode, "frame": frame, "sent": sent, "rc": rc, "sil": out}


def _bias() -> float:
    return float(os.environ.get("FORGE_BIAS_DEG", "0.5")) * 3.141592653589793 / 180.0


def _race(argv: list[str], trigger: str, echo: str, forgers: dict) -> tuple[int, int | None, dict | None]:
    """Run ``argv`` (on the bus) while a forger without the key, each time it sees ``trigger`` (cycle
    field ``echo``: k), sends each frame of ``forgers`` made from that frame's last genuine signals by
    ``forgers[name](signals, k)``, with a valid CRC and the next E2E counter. (frames sent, exit status,
    the command's JSON output)."""
    env = dict(os.environ, ACLDT_SIL_ON_BUS=CHANNEL)
    watch = open_bus(BusConfig(channel=CHANNEL))
    watch.set_filters([{"can_id": dbc.frame_id(n), "can_mask": 0x7FF, "extended": False} for n in {trigger, *forgers}])
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, env=env)
    last: dict[str, dict] = {}  # each genuine frame's last signals and E2E counter
    sent = 0
    try:
        while proc.poll() is None:
            m = watch.recv(timeout=0.2)
            if m is None:
                continue
            name = DBC_IDS[m.arbitration_id]
            values = dbc.decode(name, bytes(m.data))
            if name in forgers:
                last[name] = values
            if name != trigger:
                continue
            k = int(values[echo])
            for frame, forge in forgers.items():
                if frame in last:
                    genuine = {n: v for n, v in last[frame].items() if not n.startswith("E2E_")}
                    watch.send(can.Message(arbitration_id=dbc.frame_id(frame), is_extended_id=False, data=dbc.encode(
                        frame, forge(genuine, k), counter=(int(last[frame]["E2E_CTR"]) + 1) % 16, saturate=True)))
                    sent += 1
        stdout, _ = proc.communicate(timeout=60)
    finally:
        watch.shutdown()
        if proc.poll() is None:
            proc.kill()
    return sent, proc.returncode, json.loads(stdout) if stdout.strip() else None


def measureforge() -> dict:
    """``acldt measure --case 4 --point final`` in lockstep while the forger, on each SENSORS_AUTH of cycle
    k (before the flight software's cycle k), sends the cycle's FSW_TLM_1 and FSW_TLM_MEAS (e and r
    + ``FORGE_BIAS_DEG``) and ACT_CMD (δc + the bias): each frame the record is taken from, first."""
    bias = _bias()
    forgers = {
        "FSW_TLM_1": lambda v, k: {**v, "CYCLE": k % 65536},
        "FSW_TLM_MEAS": lambda v, k: {**v, "CYCLE_TAG": k % 16, "INJ": float(v["INJ"]) + bias,
                                      "LOOP_RETURN": float(v["LOOP_RETURN"]) + bias},
        "ACT_CMD": lambda v, k: {**v, "CYCLE_ECHO": k % 65536, "DELTA_C": float(v["DELTA_C"]) + bias},
    }
    argv = [sys.executable, "-m", "acldt_opt.cli", "measure", "--case", "4", "--point", "final", "--json", "--quiet"]
    sent, rc, out = _race(argv, "SENSORS_AUTH", "CYCLE", forgers)
    return {"sent": sent, "rc": rc, "measure": out}


if __name__ == "__main__":
    scenario, path = sys.argv[1], sys.argv[2]
    scenarios = {"fuzz": fuzz, "flood": flood, "rtflood": rtflood, "forge": forge, "measureforge": measureforge}
    result = scenarios[scenario]()
    Path(path).write_text(json.dumps(result, indent=2))
