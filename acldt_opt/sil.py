"""``acldt sil``: one transient through the CAN bus — the tuner / test-driver role.

Brings the bus up (:func:`bus_defs.vcan.run_on_vcan`: natively where the kernel has vcan, otherwise
the whole run re-executes itself inside one User-Mode Linux guest), starts the plant and the flight
software as processes (and ``candump -L`` when asked), uploads the case's parameter table and checks
the echoed CRC, resets the plant, starts the run, collects Max α from SIM_RESULT and stops
everything. Exit status 0 for a valid run, 1 for an invalid one, 2 for a usage error.

:class:`TunerClient` is the bus client alone (any python-can bus; the unit tests drive it over the
``virtual`` interface with the two nodes in threads).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import can
import numpy as np

from bus_defs import config as bus_config
from bus_defs import dbc
from flight_sw.params import PARAMS, ParamError, ParamTable
from flight_sw.upload import commit_mac, key_from_env

from .transient import RAD2DEG, TransientConfig, simulate

__all__ = ["SilError", "SilResult", "TunerClient", "register", "sil_main"]

_ON_BUS_MARKER: Final = "ACLDT_SIL_ON_BUS"
_CMD = {n: dbc.enum_value("SIM_CTRL", "CMD", n) for n in ("RESET", "START", "STOP")}
_MODES: Final = {"lockstep": dbc.enum_value("SIM_CTRL", "SIM_MODE", "LOCKSTEP"),
                 "realtime": dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME")}
_POINTS: Final = {"initial": 0, "final": 1, "custom": 2}
_FSW_FAULT: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "FAULT")
_FSW_STANDBY: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "STANDBY")
_READY: Final = dbc.enum_value("STATUS_PLANT", "PLANT_STATE", "READY")
_PLANT_FAULT: Final = dbc.enum_value("STATUS_PLANT", "PLANT_STATE", "FAULT")
_TUNER = {n: dbc.enum_value("STATUS_TUNER", "TUNER_STATE", n)
          for n in ("IDLE", "UPLOADING", "RUNNING", "DONE", "FAULT")}


class SilError(Exception):
    """The bench could not run (a node missing, an upload refused, a reset not echoed)."""


@dataclass
class SilResult:
    """The outcome of one run through the bus."""

    valid: bool
    reason: str
    max_alpha_rad: float | None
    cycles: int
    table_crc: int
    mode: str
    frame_counts: dict[str, int] = field(default_factory=dict)
    e2e_errors: dict[str, dict[str, int]] = field(default_factory=dict)
    node_faults: dict[str, dict[str, int]] = field(default_factory=dict)
    timing: dict[str, dict[str, float]] | None = None
    fsw_mode: str = "?"
    wall_s: float = 0.0

    @property
    def max_alpha_deg(self) -> float | None:
        return None if self.max_alpha_rad is None else self.max_alpha_rad * RAD2DEG

    def to_json(self) -> dict[str, Any]:
        deg = self.max_alpha_deg
        return {"valid": self.valid, "reason": self.reason, "mode": self.mode,
                "max_alpha_deg": deg, "max_alpha_deg_hex": None if deg is None else float.hex(deg),
                "max_alpha_rad": self.max_alpha_rad, "cycles": self.cycles,
                "table_crc": f"0x{self.table_crc:08X}", "fsw_mode": self.fsw_mode,
                "frame_counts": self.frame_counts, "e2e_errors": self.e2e_errors,
                "node_faults": self.node_faults, "timing": self.timing, "wall_s": self.wall_s}


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "mean": float(a.mean()), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "min": float(a.min())}


class TunerClient:
    """The tuner on one bus: upload, run control, result collection. Counts every frame it sees."""

    def __init__(self, bus: can.BusABC, *, key: bytes | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        bus_config.enlarge_receive_buffer(bus)
        self.key = key if key is not None else key_from_env()
        self.clock = clock
        self.tx = dbc.Encoder()
        self.rx = dbc.Receiver(None)  # check every frame on the bus (E2E statistics)
        self.counts: Counter[str] = Counter()
        self.errors: dict[str, Counter[str]] = {}
        self.status: dict[str, dict] = {}
        self.txn = 0
        self._tuner_state = _TUNER["IDLE"]
        self._evaluations = 0
        self._tlm: dict[str, list[float]] = {"exec": [], "latency": [], "jitter": []}
        self._overruns = 0

    # ------------------------------------------------------------------ receiving

    def _pump(self, deadline: float, until: Callable[[dbc.Received], bool] | None = None) -> dbc.Received | None:
        """Receive and book-keep frames until ``deadline``; return the first one ``until`` accepts."""
        while True:
            now = self.clock()
            if now >= deadline:
                return None
            msg = self.bus.recv(timeout=min(deadline - now, 0.1))
            if msg is None:
                continue
            got = self.rx.check(msg)
            name = got.name or f"0x{got.frame_id:03X}"
            self.counts[name] += 1
            if got.status not in (dbc.FrameCheck.OK, dbc.FrameCheck.IGNORED):
                self.errors.setdefault(name, Counter())[got.status.value] += 1
            if got.accepted and got.values is not None:
                self._book(got)
                if until is not None and until(got):
                    return got

    def _book(self, got: dbc.Received) -> None:
        v = got.values
        assert v is not None
        if got.name in ("STATUS_FSW", "STATUS_PLANT", "FAULTS_FSW", "FAULTS_PLANT"):
            self.status[got.name] = {k: x for k, x in v.items() if not k.startswith("E2E_")}
        elif got.name == "FSW_TLM_1":
            self._tlm["exec"].append(float(v["EXEC_TIME"]))
            self._tlm["latency"].append(float(v["LATENCY"]))
        elif got.name == "FSW_TLM_4":
            self._tlm["jitter"].append(float(v["JITTER"]))
            self._overruns = int(v["OVERRUNS"])

    def _send(self, name: str, values: dict) -> None:
        self.bus.send(self.tx.message(name, values))

    def _tuner_status(self, state: str) -> None:
        self._tuner_state = _TUNER[state]
        self._send("STATUS_TUNER", {"TUNER_STATE": self._tuner_state, "PARAM_TXN": self.txn & 0xFF,
                                    "EVALUATIONS": min(self._evaluations, 65535)})
        self._send("FAULTS_TUNER", self.rx.faults.as_signals())

    # ------------------------------------------------------------------ steps

    def wait_nodes(self, timeout: float = 60.0) -> None:
        """Wait for a heartbeat of the flight software and of the plant."""
        deadline = self.clock() + timeout
        seen: set[str] = set()
        while seen != {"STATUS_FSW", "STATUS_PLANT"}:
            got = self._pump(deadline, lambda g: g.name in ("STATUS_FSW", "STATUS_PLANT"))
            if got is None:
                missing = {"STATUS_FSW": "flight software", "STATUS_PLANT": "plant"}
                raise SilError(f"no heartbeat from the {' and the '.join(missing[m] for m in sorted(set(missing) - seen))} "
                               f"within {timeout:g} s")
            assert got.name is not None
            seen.add(got.name)

    def _ack(self, of: str, index: int, timeout: float) -> dict:
        want = dbc.enum_value("PARAM_ACK", "ACK_OF", of)
        got = self._pump(self.clock() + timeout,
                         lambda g: g.name == "PARAM_ACK" and int(g.values["ACK_OF"]) == want  # type: ignore[index]
                         and int(g.values["PARAM_INDEX"]) == index and int(g.values["PARAM_TXN"]) == self.txn)  # type: ignore[index]
        if got is None:
            raise SilError(f"no PARAM_ACK for {of} {index} (txn {self.txn}) within {timeout:g} s")
        return dict(got.values)  # type: ignore[arg-type]

    def send_param(self, index: int, value: float, *, strict: bool = True) -> None:
        """One PARAM_SET of the current transaction (``strict=False`` lets ±inf through)."""
        values = {"PARAM_TXN": self.txn, "PARAM_INDEX": index, dbc.param_signal(index): value}
        payload = (self.tx.encode("PARAM_SET", values) if strict
                   else dbc.encode("PARAM_SET", values, counter=self._next_counter("PARAM_SET"), strict=False))
        self.bus.send(dbc.can_message("PARAM_SET", payload))

    def _next_counter(self, name: str) -> int:
        counters = self.tx._counters  # noqa: SLF001 - keep one counter sequence for forged frames too
        c = counters.get(name, 0)
        counters[name] = (c + 1) % 16
        return c

    def set_param(self, index: int, value: float, *, timeout: float = 10.0, strict: bool = True) -> str:
        """PARAM_SET and wait for its ACK; return the reason label (``OK`` on ACK)."""
        self.send_param(index, value, strict=strict)
        ack = self._ack("SET", index, timeout)
        return dbc.enum_label("PARAM_ACK", "REASON", int(ack["REASON"]))

    def commit(self, count: int, table_crc: int, *, mac: int | None = None, timeout: float = 10.0) -> tuple[str, int]:
        """PARAM_COMMIT (MAC computed with the key unless given); return (reason label, FSW's CRC)."""
        mac = commit_mac(self.key, self.txn, count, table_crc) if mac is None else mac
        self._send("PARAM_COMMIT", {"PARAM_COUNT": count, "TABLE_CRC": table_crc, "AUTH_MAC": mac})
        ack = self._ack("COMMIT", 0, timeout)
        return dbc.enum_label("PARAM_ACK", "REASON", int(ack["REASON"])), int(ack["TABLE_CRC"])

    def new_transaction(self) -> int:
        self.txn = (self.txn % 255) + 1
        return self.txn

    def upload(self, table: ParamTable, *, timeout: float = 10.0) -> int:
        """Upload a complete table, commit it and wait for the echo of its CRC in STATUS_FSW."""
        self._tuner_status("UPLOADING")
        self.new_transaction()
        values = [getattr(table, p.name) for p in PARAMS]
        for spec, value in zip(PARAMS, values, strict=True):
            reason = self.set_param(spec.index, value, timeout=timeout)
            if reason != "OK":
                raise SilError(f"PARAM_SET {spec.name} = {value!r} refused: {reason}")
        crc = dbc.param_table_crc(values)
        reason, echoed = self.commit(len(values), crc, timeout=timeout)
        if reason != "OK":
            raise SilError(f"PARAM_COMMIT refused: {reason}")
        if echoed != crc:
            raise SilError(f"PARAM_COMMIT acknowledged with CRC 0x{echoed:08X}, sent 0x{crc:08X}")
        got = self._pump(self.clock() + timeout, lambda g: g.name == "STATUS_FSW"
                         and int(g.values["PARAM_CRC"]) == crc and int(g.values["PARAM_TXN"]) == self.txn)  # type: ignore[index]
        if got is None:
            raise SilError(f"STATUS_FSW never echoed the table CRC 0x{crc:08X}")
        return crc

    def sim_ctrl(self, cmd: str, *, mode: str = "lockstep", case: int = 1, point: str = "custom",
                 noise: bool = True, seed: int = 1) -> None:
        self._send("SIM_CTRL", {"CMD": _CMD[cmd], "SIM_MODE": _MODES[mode], "NOISE": int(noise),
                                "POINT": _POINTS[point], "CASE_NUM": case, "CONDITION": 0, "SEED": seed})

    def reset(self, *, case: int, point: str, mode: str, noise: bool, seed: int, timeout: float = 10.0) -> None:
        """SIM_CTRL RESET and wait for the plant to echo READY with what was loaded."""
        self.sim_ctrl("RESET", mode=mode, case=case, point=point, noise=noise, seed=seed)
        got = self._pump(self.clock() + timeout, lambda g: g.name == "STATUS_PLANT" and int(g.values["CASE_NUM"]) == case  # type: ignore[index]
                         and int(g.values["PLANT_STATE"]) in (_READY, _PLANT_FAULT))  # type: ignore[index]
        if got is None:
            raise SilError(f"the plant did not report READY within {timeout:g} s of RESET")
        if int(got.values["PLANT_STATE"]) != _READY:  # type: ignore[index]
            raise SilError("the plant refused the RESET (state FAULT; see its log)")

    def run(self, *, mode: str, table_crc: int, progress_timeout: float = 20.0,
            total_timeout: float = 600.0) -> SilResult:
        """START, then collect frames until SIM_RESULT, an FSW FAULT, or no progress."""
        self.counts.clear()
        self.errors.clear()
        self._tlm = {"exec": [], "latency": [], "jitter": []}
        self._tuner_state = _TUNER["RUNNING"]
        start = self.clock()
        self.sim_ctrl("START", mode=mode)
        end = start + total_timeout
        progress = start + progress_timeout
        result = dbc.CheckedPair()  # SIM_MAX_ALPHA, trusted only with SIM_RESULT's CRC of it
        valid, reason, max_alpha, cycles = False, "", None, 0
        while True:
            got = self._pump(min(progress, end), lambda g: g.name in ("TRUTH_1", "SIM_MAX_ALPHA", "SIM_RESULT",
                                                                      "STATUS_FSW"))
            now = self.clock()
            if got is None:
                reason = ("no progress for %g s (plant or flight software silent)" % progress_timeout
                          if now >= progress else "run exceeded %g s" % total_timeout)
                break
            v = got.values
            assert v is not None
            if got.name == "TRUTH_1":
                progress = now + progress_timeout
            elif got.name == "STATUS_FSW" and int(v["FSW_MODE"]) == _FSW_FAULT:
                reason = "flight software in FAULT"
                break
            elif (pair := result.add(got)) is not None:
                cycles = int(pair.check["CYCLES"])
                state = dbc.enum_label("SIM_RESULT", "PLANT_STATE", int(pair.check["PLANT_STATE"]))
                if not pair.verified:
                    reason = "SIM_MAX_ALPHA missing or does not match SIM_RESULT.MAX_ALPHA_CRC"
                    break
                max_alpha = float(pair.value["MAX_ALPHA"])  # type: ignore[index]
                valid = bool(pair.check["VALID"])
                reason = "completed" if valid else f"plant reports the run invalid ({state})"
                break
        wall = self.clock() - start
        # Let the nodes' next heartbeats (their final fault counters) arrive, then say we are done.
        self._pump(self.clock() + 0.25)
        self._evaluations += 1
        self._tuner_status("DONE" if valid else "FAULT")
        fsw_mode = self.status.get("STATUS_FSW", {}).get("FSW_MODE")
        timing = None
        if mode == "realtime":
            period_us = [1e4 + j for j in self._tlm["jitter"][1:]]
            timing = {"exec_time_us": _stats(self._tlm["exec"]), "latency_us": _stats(self._tlm["latency"]),
                      "period_us": _stats(period_us),
                      "abs_jitter_us": _stats([abs(j) for j in self._tlm["jitter"][1:]]),
                      "overruns": {"fsw": self._overruns,
                                   "plant": int(self.status.get("STATUS_PLANT", {}).get("OVERRUNS", 0))}}
        return SilResult(
            valid=valid, reason=reason, max_alpha_rad=max_alpha if valid else (max_alpha or None),
            cycles=cycles, table_crc=table_crc, mode=mode, frame_counts=dict(sorted(self.counts.items())),
            e2e_errors={k: dict(c) for k, c in self.errors.items()},
            node_faults={n: dict(self.status[f"FAULTS_{n}"]) for n in ("FSW", "PLANT") if f"FAULTS_{n}" in self.status},
            timing=timing, wall_s=wall,
            fsw_mode=dbc.enum_label("STATUS_FSW", "FSW_MODE", int(fsw_mode)) if fsw_mode is not None else "?")


# ---------------------------------------------------------------------- processes


def _die_with_parent() -> None:  # pragma: no cover - runs in the child
    """In a child: get SIGTERM when the driver dies, whatever kills it (no orphans)."""
    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@contextlib.contextmanager
def _processes(commands: list[tuple[str, list[str], Any]]) -> Iterator[dict[str, subprocess.Popen]]:
    """Start each (name, argv, stdout) in its own process group; stop them all on exit."""
    procs: dict[str, subprocess.Popen] = {}
    try:
        for name, argv, stdout in commands:
            procs[name] = subprocess.Popen(argv, stdout=stdout, start_new_session=True,
                                           preexec_fn=_die_with_parent)
            if name == "candump":
                _wait_for_socket(procs[name])
        yield procs
    finally:
        for proc in procs.values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10.0
        for proc in procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def _settle_capture(path: Path, quiet_s: float = 0.5, timeout: float = 10.0) -> None:
    """Let candump write out what is still queued on its socket (under load it lags the bus):
    wait until the capture file has stopped growing for ``quiet_s``, at most ``timeout``."""
    end = time.monotonic() + timeout
    size, since = -1, time.monotonic()
    while time.monotonic() < end:
        now_size = path.stat().st_size if path.exists() else 0
        if now_size != size:
            size, since = now_size, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.05)


def _wait_for_socket(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """Wait until ``proc`` (candump) holds a socket, so that it sees the first frame of the run."""
    deadline = time.monotonic() + timeout
    fd_dir = Path(f"/proc/{proc.pid}/fd")
    while time.monotonic() < deadline and proc.poll() is None:
        with contextlib.suppress(OSError):
            if any(os.readlink(fd).startswith("socket:") for fd in fd_dir.iterdir()):
                time.sleep(0.05)  # socket → bind
                return
        time.sleep(0.01)
    if proc.poll() is not None:
        raise SilError(f"candump exited at once (status {proc.returncode})")


def _on_bus(args: argparse.Namespace) -> int:
    """The run itself, on a bus that exists (host vcan or inside the guest)."""
    from plant_sim.vehicle import load_vehicle

    from .cases import case_plant, fsw_table, get_case, load_params_file

    case = get_case(args.case)
    if args.params:
        design, point = load_params_file(args.params, case), "custom"
    else:
        design, point = dict(case.point(args.point).params), args.point
    vehicle = load_vehicle(args.vehicle) if args.vehicle else load_vehicle()
    pm = case_plant(case, vehicle)
    table = fsw_table(case, design, pm)
    cfg = bus_config.BusConfig.from_args(args)
    bus_args = ["--can-interface", cfg.interface, "--can-channel", cfg.channel]
    py = sys.executable
    plant_cmd = [py, "-m", "plant_sim", *bus_args, "--condition", pm.condition.name,
                 "--lockstep-timeout", str(args.lockstep_timeout)]
    if args.vehicle:
        plant_cmd += ["--vehicle", str(Path(args.vehicle).resolve())]
    fsw_cmd = [py, "-m", "flight_sw", *bus_args, "--period", repr(vehicle.timing.sample_period_s)]
    commands: list[tuple[str, list[str], Any]] = []
    log_file = None
    if args.candump:
        log_file = open(args.candump, "wb")  # noqa: SIM115 - closed in finally
        # line-buffered, so the capture on disk follows the bus and can be drained before the stop
        commands.append(("candump", ["stdbuf", "-oL", "candump", "-L", "-r", str(16 << 20), cfg.channel],
                         log_file))
    commands += [("plant", plant_cmd, subprocess.DEVNULL if args.json else None),
                 ("fsw", fsw_cmd, subprocess.DEVNULL if args.json else None)]
    noise = not args.no_noise
    in_process: float | None = None
    try:
        bus = bus_config.open_bus(cfg)
        try:
            with _processes(commands):
                client = TunerClient(bus)
                client.wait_nodes(timeout=args.start_timeout)
                crc = client.upload(table)
                client.reset(case=case.number, point=point, mode=args.mode, noise=noise, seed=args.seed)
                result = client.run(mode=args.mode, table_crc=crc, progress_timeout=args.progress_timeout)
                client.sim_ctrl("STOP", mode=args.mode)
                if args.candump:
                    _settle_capture(Path(args.candump))
        finally:
            bus.shutdown()
    except SilError as exc:
        print(f"acldt sil: error: {exc}", file=sys.stderr)
        return 1
    finally:
        if log_file is not None:
            log_file.close()
    if args.mode == "lockstep" and not args.no_compare:
        ref = simulate(pm, table, TransientConfig(noise=noise, seed=args.seed, wire=True))
        in_process = float(ref.max_alpha_deg[0])
    _report(args, case.number, point, result, in_process)
    return 0 if result.valid else 1


def _report(args: argparse.Namespace, case: int, point: str, r: SilResult, in_process: float | None) -> None:
    out = {"case": case, "point": point, **r.to_json()}
    if in_process is not None:
        out["in_process_wire_max_alpha_deg"] = in_process
        out["bit_exact"] = r.max_alpha_deg is not None and r.max_alpha_deg == in_process
    if args.json:
        print(json.dumps(out, indent=2))
        return
    deg = r.max_alpha_deg
    print(f"acldt sil: case {case}, point {point}, {r.mode}: {'valid' if r.valid else 'INVALID'} ({r.reason})")
    print(f"Max alpha: {'-' if deg is None else f'{deg:.10f} deg ({float.hex(deg)})'}, {r.cycles} cycles, "
          f"table CRC 0x{r.table_crc:08X}, {r.wall_s:.2f} s wall")
    if in_process is not None:
        print(f"in-process (wire) Max alpha: {in_process:.10f} deg; bit-exact: {'yes' if out['bit_exact'] else 'NO'}")
    print("frames seen: " + ", ".join(f"{k} {v}" for k, v in r.frame_counts.items()))
    errors = ", ".join(f"{k}: {dict(v)}" for k, v in r.e2e_errors.items()) or "none"
    print(f"E2E errors seen by the tuner: {errors}")
    for node, faults in r.node_faults.items():
        print(f"FAULTS_{node}: " + ", ".join(f"{k} {v}" for k, v in faults.items() if not k.startswith("E2E")))
    if r.timing:
        for key, s in r.timing.items():
            if key == "overruns":
                print(f"overruns: flight software {s['fsw']}, plant {s['plant']}")
            elif s.get("n"):
                print(f"{key}: mean {s['mean']:.1f}, p99 {s['p99']:.1f}, max {s['max']:.1f} (n {s['n']})")


def sil_main(args: argparse.Namespace, argv: list[str]) -> int:
    """``acldt sil``: re-execute on the bus (host vcan or one UML guest) unless already there."""
    import logging

    from bus_defs.vcan import VcanError, run_on_vcan

    vcan_log = logging.getLogger("bus_defs.vcan")  # its one line says native or guest
    if not logging.getLogger().handlers and not vcan_log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        vcan_log.addHandler(handler)
        vcan_log.setLevel(logging.INFO)
    if os.environ.get(_ON_BUS_MARKER) == args.can_channel_resolved:
        return _on_bus(args)
    env = dict(os.environ, **{_ON_BUS_MARKER: args.can_channel_resolved})
    try:
        return run_on_vcan([sys.executable, "-m", "acldt_opt.cli", "sil", *argv], channel=args.can_channel_resolved,
                           env=env, timeout=args.timeout)
    except VcanError as exc:
        print(f"acldt sil: error: {exc}", file=sys.stderr)
        return 1


def _cmd_sil(args: argparse.Namespace) -> int:
    cfg = bus_config.BusConfig.from_args(args)
    args.can_channel_resolved = cfg.channel
    if cfg.interface != "socketcan":
        raise ParamError(f"acldt sil runs on SocketCAN (vcan), not {cfg.interface!r}")
    signal.signal(signal.SIGTERM, _terminate)
    if args.params is None and args.point is None:
        args.point = "final"
    return sil_main(args, _sil_argv(args))


def _cmd_plant(args: argparse.Namespace) -> int:
    from plant_sim.node import main as plant_main

    return plant_main(list(args.rest), prog="acldt plant")


def _cmd_fsw(args: argparse.Namespace) -> int:
    from flight_sw.node import main as fsw_main

    return fsw_main(list(args.rest), prog="acldt fsw")


def register(subparsers: Any) -> None:
    """Add ``sil``, ``plant`` and ``fsw`` to the ``acldt`` command line."""
    s = subparsers.add_parser("sil", help="one transient through the CAN bus (plant + flight software "
                              "processes on vcan)")
    s.add_argument("--case", type=int, required=True, choices=range(1, 7), metavar="N")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--point", choices=("initial", "final"), default=None, help="published point (default final)")
    g.add_argument("--params", metavar="FILE.toml", help="design parameters (as acldt evaluate)")
    s.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    s.add_argument("--candump", metavar="FILE.log", help="capture the bus with candump -L into FILE.log")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--no-noise", action="store_true", help="turn IMU noise off (quantisation stays)")
    s.add_argument("--seed", type=int, default=1, help="IMU noise seed (default 1)")
    s.add_argument("--vehicle", metavar="FILE.toml", help="vehicle file (default: the package's)")
    s.add_argument("--no-compare", action="store_true", help="lockstep: skip the in-process wire evaluation")
    s.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                   help="plant: seconds to wait for a cycle's ACT_CMD before the run is invalid (default 5)")
    s.add_argument("--progress-timeout", type=float, default=20.0, metavar="S",
                   help="tuner: seconds without TRUTH before the run is invalid (default 20)")
    s.add_argument("--start-timeout", type=float, default=60.0, metavar="S",
                   help="seconds to wait for both processes' first heartbeat (default 60)")
    s.add_argument("--timeout", type=float, default=900.0, metavar="S",
                   help="whole command, guest boot included (default 900)")
    bus_config.add_bus_arguments(s)
    s.set_defaults(func=_cmd_sil)
    for name, func, what in (("plant", _cmd_plant, "the plant process (python -m plant_sim)"),
                             ("fsw", _cmd_fsw, "the flight-software process (python -m flight_sw)")):
        p = subparsers.add_parser(name, help=what, add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=func)


def _sil_argv(args: argparse.Namespace) -> list[str]:
    """The ``acldt sil`` arguments of ``args`` again (paths made absolute), to re-execute on the bus."""
    out = ["--case", str(args.case)]
    out += ["--params", str(Path(args.params).resolve())] if args.params else ["--point", args.point]
    out += ["--mode", args.mode, "--seed", str(args.seed), "--lockstep-timeout", repr(args.lockstep_timeout),
            "--progress-timeout", repr(args.progress_timeout), "--start-timeout", repr(args.start_timeout),
            "--can-channel", args.can_channel_resolved]
    if args.candump:
        out += ["--candump", str(Path(args.candump).resolve())]
    if args.vehicle:
        out += ["--vehicle", str(Path(args.vehicle).resolve())]
    out += [flag for flag, on in (("--json", args.json), ("--no-noise", args.no_noise),
                                  ("--no-compare", args.no_compare)) if on]
    return out


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # the finally-blocks stop every process
