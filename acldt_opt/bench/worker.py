"""A bench worker: one plant + flight-software pair on its own bus, serving transient evaluations.

``python -m acldt_opt.bench.worker --dir DIR --case N --channel vcanK [--backend B] [--vehicle FILE]``
re-executes itself where the bus is (host vcan, or its own User-Mode Linux guest: one CPU each),
starts the two nodes and keeps them running, and serves requests that the host-side
:class:`~acldt_opt.bench.bus_evaluator.BusEvaluator` puts into ``DIR`` (a folder both sides see; the
guest's root is the host's ``/``). The transport is the project's one (:mod:`bus_defs.mailbox`): plain
files, each written whole and renamed into place, polled every :data:`POLL_S`:

* ``req-NNNNNN.json`` (host → worker): ``{"seq", "table": {name: float.hex}, "noise", "seed"}`` and,
  test hook only, ``"kill": {"node": "fsw"|"plant", "at_cycle": K}`` (SIGKILL that node when the run
  reaches cycle K: the kill-and-continue test, which cannot reach a pid inside the guest);
  ``"vehicle": {"path": FILE.toml, "condition": NAME}`` (optional: the vehicle the plant flies from this
  request on, handed over through the plant's vehicle slot, ``DIR/vehicle-slot.json``, taken at the
  next RESET; both processes keep running; the run's authenticated result must name it
  (PLANT_REPORT_2.VEHICLE_CRC) or the attempt fails: a Monte Carlo draw's dispersed vehicle,
  docs/scaling.md);
* ``rep-NNNNNN.json`` (worker → host): ``{"seq", "ok", "max_alpha_rad": hex, "valid", "diverged",
  "reason", "cycles", "alpha_rad": [hex per cycle], "attempts", "restarts", "run_s", "serve_s"}`` or
  ``{"seq", "ok": false, "error": ...}`` after :data:`ATTEMPTS` failed attempts;
* ``status.json`` (worker, every :data:`BEAT_S` and at every change of state: a
  :class:`~bus_defs.mailbox.Heartbeat`): ``{"beat", "state", "pid", "nodes": {name: pid}, "runs",
  "restarts", "error"}``; the host judges the worker alive by ``beat`` changing
  (:class:`~bus_defs.mailbox.HeartbeatWatcher`);
* ``stop`` (host, a :class:`~bus_defs.mailbox.Flag`): the worker stops its nodes and exits.

One evaluation: upload the table (authenticated commit, the CRC of its authenticated answer checked:
:meth:`~acldt_opt.bench.tuner.TunerClient.upload`), RESET (case, ``custom`` point, lockstep, noise,
seed), the lockstep run, STOP; Max α is the plant's binary64 SIM_MAX_ALPHA (authenticated), the α
history is TRUTH_2.ALPHA of every cycle (24-bit wire format, 2⁻²⁰ rad). A node that died (its process
polled) or a run that did not complete is restarted and the evaluation tried again, up to
:data:`ATTEMPTS` times. The tuner's socket hears only the frames it uses (kernel filters), so the one
guest CPU is left to the plant and the flight software.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import can

from bus_defs import config as bus_config
from bus_defs import dbc
from bus_defs.cycle_auth import CycleVerifier
from bus_defs.keyring import KeyRing
from bus_defs.mailbox import Flag, Heartbeat, post_json, wait_json
from bus_defs.node_runtime import CAN_RTR_FLAG
from flight_sw.config import FSW_BACKEND
from flight_sw.errors import ParamError
from flight_sw.params import ParamTable, make_table
from flight_sw.upload import BenchKeyError, default_key_path
from plant_sim.schema import DataError
from plant_sim.vehicle import PlantModel, Vehicle, flown_crc, load_vehicle, plant_model

from ..analysis.cases import case_plant, get_case
from ..errors import BenchError
from .launcher import already_on_bus, node_exited, on_bus, processes
from .sil import node_commands, plant_flies
from .tuner import RUN_FRAMES, START_TIMEOUT_S, SilError, SilResult, TunerClient

POLL_S: Final = 0.01  # request polling period
BEAT_S: Final = 0.5  # status.json this often (a thread of its own)
ATTEMPTS: Final = 3  # tries of one evaluation (restarting the nodes in between)
IDLE_EXIT_S: Final = 3600.0  # exit when no request came for this long (an abandoned run folder)
#: the frames the tuner needs: the results and their authenticators, status, security counters, ACKs,
#: and the α history (the TRUTH frames with their authenticator: α is taken only from authenticated cycles)
TUNER_FRAMES: Final = (*RUN_FRAMES, "PARAM_ACK", "PARAM_ACK_AUTH", *dbc.cycle_set_frames("TRUTH"), "TRUTH_AUTH")


class AlphaHistory(can.Listener):
    """TRUTH_1 (cycle) and TRUTH_2 (α) of one run: α in rad per cycle, as the bus carries it; and
    the test hook that SIGKILLs a node when the run reaches a cycle."""

    def __init__(self, key: bytes, run_freshness: Callable[[], int]) -> None:
        self.rx = dbc.Receiver(None)
        self._ids = {dbc.frame_id(n): n for n in (*dbc.cycle_set_frames("TRUTH"), "TRUTH_AUTH")}
        self.alpha: dict[int, float] = {}
        self.kill_at: tuple[int, int] | None = None  # (cycle, pid)
        #: α of a cycle is taken only when TRUTH_AUTH vouches for the cycle's TRUTH frames (docs/security.md)
        self.truth = CycleVerifier(key, "TRUTH_AUTH")
        self._run_freshness = run_freshness

    @property
    def frame_ids(self) -> frozenset[int]:
        """The frames it needs (TunerClient lets only these through to it, besides its own)."""
        return frozenset(self._ids)

    def clear(self) -> None:
        """Before a run: no α yet, and no counter history (the nodes may have been restarted)."""
        self.alpha.clear()
        self.rx.reset()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id not in self._ids or msg.is_extended_id:
            return
        got = self.rx.check(msg)
        if got.values is None or not got.accepted:
            return
        if self.truth.run_freshness != self._run_freshness():  # a new run: its START binds the MACs
            self.truth.start(self._run_freshness())
        if got.name == "TRUTH_AUTH":
            released = self.truth.auth(int(got.values["CYCLE"]), int(got.values["AUTH_MAC"]))
            if released is not None:
                k = int(got.values["CYCLE"])
                self.alpha[k] = float(dbc.decode("TRUTH_2", released["TRUTH_2"])["ALPHA"])
            return
        if got.name == "TRUTH_1":
            k = int(got.values["CYCLE"])
            if not self.truth.is_new(k):
                return  # a cycle already authenticated: a replay
            if self.kill_at is not None and k >= self.kill_at[0]:  # the test hook (a forged cycle may fire it)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.kill_at[1], signal.SIGKILL)
                self.kill_at = None
        # a candidate of its cycle until TRUTH_AUTH vouches for it: no state moves on the frame itself
        self.truth.offer(str(got.name), got.values, got.payload)

    def series(self, cycles: int, fill: bool = False) -> list[float] | None:
        """α at cycles 0 … ``cycles``-1; None when one is missing, unless ``fill`` (a diverged run,
        whose NaN α the plant could not encode: NaN there)."""
        if not fill and any(k not in self.alpha for k in range(cycles)):
            return None
        return [self.alpha.get(k, math.nan) for k in range(cycles)]


class Bench:
    """The two nodes on ``channel`` and the tuner driving them; restarts the nodes when asked."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.case = get_case(args.case)
        try:
            self.key = KeyRing(default_key_path())  # its newest key; a rotation is taken at the next RESET
        except BenchKeyError as exc:
            raise BenchError(str(exc)) from None
        self.bus_config = bus_config.BusConfig(interface="socketcan", channel=args.channel)
        #: the vehicle file and flight condition the plant flies (a request may hand over another)
        self.flying: tuple[str | None, str | None] = (args.vehicle, None)
        #: where the plant takes another vehicle at a RESET (plant_sim.config.VehicleSlot); none yet
        self.slot = Path(args.dir) / "vehicle-slot.json"
        self.slot.unlink(missing_ok=True)
        self.commands = self._commands(*self.flying)
        self.bus = bus_config.open_bus(self.bus_config)
        self.bus.set_filters([{"can_id": dbc.frame_id(n), "can_mask": 0x7FF | CAN_RTR_FLAG, "extended": False}
                              for n in TUNER_FRAMES])
        self.history = AlphaHistory(self.key, lambda: self.client.run_freshness)
        # lean: during a run the kernel lets through what the tuner and the history consume
        self.client = TunerClient(self.bus, key=self.key, listeners=[self.history], watch_all=False)
        self._stacks: dict[str, contextlib.ExitStack] = {}
        self.procs: dict[str, Any] = {}
        self.restarts = 0
        self.phases: dict[str, float] = {}  # the last evaluation's upload, reset and run times

    def _plant(self, vehicle_path: str | None, condition: str | None) -> tuple[Vehicle, PlantModel]:
        """The vehicle file (None: the package's) at ``condition`` (None: the case's); DataError if not."""
        vehicle = load_vehicle(vehicle_path) if vehicle_path is not None else load_vehicle()
        return vehicle, plant_model(vehicle, condition) if condition is not None else case_plant(self.case, vehicle)

    def _commands(self, vehicle_path: str | None, condition: str | None) -> list[tuple[str, list[str], Any]]:
        vehicle, pm = self._plant(vehicle_path, condition)
        self.vehicle_crc = plant_flies(vehicle, pm)
        return node_commands(self.bus_config, vehicle, pm, vehicle_path=vehicle_path, backend=self.args.backend,
                             vehicle_slot=self.slot, stdout=None)

    def _start_nodes(self, names: tuple[str, ...]) -> None:
        for name, argv, out in self.commands:
            if name in names:
                stack = self._stacks[name] = contextlib.ExitStack()
                self.procs.update(stack.enter_context(processes([(name, argv, out)])))
        self.client.wait_nodes(timeout=self.args.start_timeout, exited=node_exited(self.procs))

    def _stop_nodes(self, names: tuple[str, ...]) -> None:
        for name in names:
            stack = self._stacks.pop(name, None)
            if stack is not None:
                stack.close()
            self.procs.pop(name, None)
        # the old nodes' last heartbeats are still queued on the tuner's socket: drop them, so that
        # the heartbeats start() waits for are the new nodes' (sent from their serve loops: they
        # listen), not a dead node's
        while self.bus.recv(timeout=0.0) is not None:
            pass
        self.client.rx.reset()  # the new nodes' E2E counters start afresh

    def start(self) -> None:
        self._start_nodes(("plant", "fsw"))

    def stop(self) -> None:
        self._stop_nodes(("plant", "fsw"))

    def restart(self, why: str) -> None:
        log(f"restarting the nodes: {why}")
        self.stop()
        self.restarts += 1
        self.start()

    def fly(self, vehicle_path: str | None, condition: str | None) -> float:
        """Hand the plant the vehicle (file) and condition a request names: written into its vehicle
        slot, which it takes at the next RESET (neither process restarts; a restarted plant takes it
        at its first); the run's result must name it (:attr:`TunerClient.vehicle_crc`). The seconds it
        took (0 when already handed over); DataError, nothing written, for one that cannot be flown."""
        if (vehicle_path, condition) == self.flying:
            return 0.0
        t0 = time.perf_counter()
        _, pm = self._plant(vehicle_path, condition)
        path = str(Path(vehicle_path).resolve()) if vehicle_path is not None else None  # None: the package's vehicle
        post_json(self.slot, {"vehicle": path, "condition": pm.condition.name}, durable=False)
        self.vehicle_crc = flown_crc(pm)
        self.flying = (vehicle_path, condition)
        return time.perf_counter() - t0

    def dead(self) -> list[str]:
        return [name for name, p in self.procs.items() if p.poll() is not None]

    def close(self) -> None:
        self.stop()
        self.bus.shutdown()

    def run_once(self, table: ParamTable, noise: bool, seed: int) -> tuple[SilResult, list[float] | None]:
        t0 = time.perf_counter()
        crc = self.client.upload(table)
        t1 = time.perf_counter()
        self.client.vehicle_crc = self.vehicle_crc  # a result naming another vehicle is refused
        self.client.reset(case=self.case.number, point="custom", mode="lockstep", noise=noise, seed=seed)
        self.history.clear()
        t2 = time.perf_counter()
        result = self.client.run(mode="lockstep", table_crc=crc, progress_timeout=self.args.progress_timeout)
        self.client.sim_ctrl("STOP", mode="lockstep")
        self.phases = {"upload_s": t1 - t0, "reset_s": t2 - t1, "lockstep_s": time.perf_counter() - t2}
        return result, self.history.series(result.cycles, fill=diverged_result(result))


def diverged_result(r: SilResult) -> bool:
    """A run the plant ended because |α| left the envelope: invalid, STOPPED, before the last cycle."""
    alpha = r.max_alpha_rad
    return (not r.valid and r.reason.endswith("(STOPPED)") and r.cycles < 500
            and (alpha is None or not math.isfinite(alpha) or alpha > 0.5))


def request_table(req: dict) -> ParamTable | str:
    """The request's table, checked by :func:`flight_sw.params.make_table`; else why it is refused."""
    try:
        values = {k: float.fromhex(v) for k, v in req["table"].items()}
        return make_table(values)
    except ParamError as exc:
        return f"request {req.get('seq')} refused: {exc}"
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        return f"request {req.get('seq')} refused: its table is not name -> float.hex ({exc!r})"


def evaluate(bench: Bench, req: dict) -> dict:
    """One request, with up to :data:`ATTEMPTS` tries (the nodes restarted after a failed one). A table
    :func:`flight_sw.params.make_table` refuses (a value out of range, a parameter missing or unknown)
    is never run: the reply says ``refused`` and why."""
    table = request_table(req)
    if isinstance(table, str):
        log(table)
        return {"seq": req.get("seq"), "ok": False, "refused": True, "attempts": 0, "restarts": 0, "error": table}
    kill = req.get("kill")
    t0 = time.perf_counter()
    try:  # the draw's vehicle (and condition), into the plant's slot: taken at the RESET, kept by a restart
        flying = bench.flying if req.get("vehicle") is None else (str(req["vehicle"]["path"]),
                                                                   str(req["vehicle"]["condition"]))
        plant_s = bench.fly(*flying)
    except (DataError, KeyError, TypeError) as exc:
        why = f"request {req.get('seq')} refused: its vehicle cannot be flown ({exc})"
        log(why)
        return {"seq": req.get("seq"), "ok": False, "refused": True, "attempts": 0, "restarts": 0, "error": why}
    error = ""
    errors: list[str] = []  # why each failed attempt failed (in the reply, the journal and the log)
    restarts0 = bench.restarts
    for attempt in range(1, ATTEMPTS + 1):
        dead = bench.dead()
        if dead:
            bench.restart(f"{' and '.join(dead)} not running")
        try:
            if kill is not None and attempt == 1:
                bench.history.kill_at = (int(kill["at_cycle"]), bench.procs[kill["node"]].pid)
            t_run = time.perf_counter()
            r, alpha = bench.run_once(table, bool(req["noise"]), int(req["seed"]))
            run_s = time.perf_counter() - t_run
        except SilError as exc:
            error = f"attempt {attempt}: {exc}"
            errors.append(error)
            log(error)
            bench.restart(str(exc))
            continue
        finally:
            bench.history.kill_at = None
        diverged = diverged_result(r)
        if (r.valid or diverged) and alpha is not None and not bench.dead():
            return {"seq": req["seq"], "ok": True, "valid": r.valid, "diverged": diverged, "reason": r.reason,
                    "max_alpha_rad": float.hex(float(r.max_alpha_rad)) if r.max_alpha_rad is not None else None,
                    "cycles": r.cycles, "alpha_rad": [float.hex(a) for a in alpha], "attempts": attempt,
                    "restarts": bench.restarts - restarts0, "run_s": run_s, "serve_s": time.perf_counter() - t0,
                    "phases": {**{k: round(v, 4) for k, v in bench.phases.items()},
                               "vehicle_handover_s": round(plant_s, 4)},
                    "errors": errors,
                    "table_crc": f"0x{r.table_crc:08X}"}
        error = (f"attempt {attempt}: run {r.reason}, {r.cycles} cycles"
                 + ("" if alpha is not None else ", α history incomplete")
                 + (f", {' and '.join(bench.dead())} died" if bench.dead() else ""))
        errors.append(error)
        log(error)
        bench.restart(error)
    return {"seq": req["seq"], "ok": False, "attempts": ATTEMPTS, "restarts": bench.restarts - restarts0,
            "error": f"{ATTEMPTS} attempts failed: " + "; ".join(errors)}


def log(line: str) -> None:
    print(f"bench worker: {line}", file=sys.stderr, flush=True)


def serve(args: argparse.Namespace) -> int:
    folder = Path(args.dir)
    status = Heartbeat(folder / "status.json", {"state": "starting", "pid": os.getpid(), "nodes": {}, "runs": 0,
                                                "restarts": 0, "error": None})
    status.beat()
    status.start(BEAT_S)  # the host takes a worker whose status stops changing for hung
    try:
        bench = Bench(args)
    except (BenchError, OSError, ValueError) as exc:
        status.stop()
        status.beat(state="failed", error=f"cannot open the bench: {exc}")
        return 1
    try:
        bench.start()
        status.beat(state="ready", nodes={n: p.pid for n, p in bench.procs.items()})
        return _loop(folder, bench, status)
    except SilError as exc:
        status.beat(state="failed", error=str(exc))
        return 1
    finally:
        status.stop()
        bench.close()


def _loop(folder: Path, bench: Bench, status: Heartbeat) -> int:
    stop = Flag(folder / "stop")
    seq = 1
    while not stop.is_set():
        req_path = folder / f"req-{seq:06d}.json"
        req = wait_json(req_path, IDLE_EXIT_S, poll_s=POLL_S, until=stop.is_set)
        if req is None:
            if stop.is_set():
                break
            log(f"no request for {IDLE_EXIT_S:g} s: exiting")
            return 0
        status.beat(state="busy")
        reply = evaluate(bench, req)
        post_json(folder / f"rep-{seq:06d}.json", reply)
        req_path.unlink(missing_ok=True)
        status.beat(state="ready", runs=status.fields["runs"] + 1, restarts=bench.restarts,
                    nodes={n: p.pid for n, p in bench.procs.items()})
        seq += 1
    return 0


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.bench.worker", description=__doc__.split("\n")[0])
    p.add_argument("--dir", required=True, help="the bench's request folder")
    p.add_argument("--case", type=int, required=True)
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--backend", default=FSW_BACKEND)
    p.add_argument("--vehicle", default=None)
    p.add_argument("--start-timeout", type=float, default=START_TIMEOUT_S)
    p.add_argument("--progress-timeout", type=float, default=10.0)
    return p.parse_args(argv)


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse(argv)
    if not already_on_bus(args.channel):
        # SIGTERM (also sent when the host evaluator dies: PR_SET_PDEATHSIG) stops the guest like Ctrl-C
        signal.signal(signal.SIGTERM, _interrupt)
        try:
            return on_bus([sys.executable, "-m", "acldt_opt.bench.worker", *argv], args.channel, timeout=None)
        except KeyboardInterrupt:
            return 130
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop the nodes on the way out
    with contextlib.suppress(KeyboardInterrupt):
        return serve(args)
    return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
