"""The tuner: the bus client that uploads parameter tables to the running flight software, resets
and starts the plant, and collects the result (the tuner / test-driver role of docs/bus.md).

:class:`TunerClient` works on any python-can bus: ``acldt sil`` drives it on SocketCAN (vcan), the
unit tests over the ``virtual`` interface with the two nodes in threads.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import can
import numpy as np

from bus_defs import config as bus_config
from bus_defs import dbc, secoc
from bus_defs.cycle_auth import AuthCounters, CycleVerifier, authenticator_of, covered
from bus_defs.freshness import FRESHNESS_WINDOW
from bus_defs.keyring import KeyRing, as_ring
from bus_defs.ports import InputPorts
from bus_defs.rawcan import FrameIO, exact_filters
from flight_sw.params import PARAMS, ParamTable
from flight_sw.upload import commit_mac, default_key_path

from ..analysis.transient import RAD2DEG
from ..bus_host.host_watch import HOST_TIMELINE_ENV, host_during
from ..errors import BenchError
from .load import (
    MAX_LATE_FRACTION,
    LoadProbe,
    interface_frames,
    judge,
    late_spans,
    load_report,
    merge_hosts,
    merge_loads,
)

__all__ = ["BATCH_S", "RUN_FRAMES", "SilError", "SilResult", "TunerClient", "merge_runs", "run_filters", "timing_of"]

_CMD = {n: dbc.enum_value("SIM_CTRL", "CMD", n) for n in ("RESET", "START", "STOP")}
_MODES: Final = {"lockstep": dbc.enum_value("SIM_CTRL", "SIM_MODE", "LOCKSTEP"),
                 "realtime": dbc.enum_value("SIM_CTRL", "SIM_MODE", "REALTIME")}
_POINTS: Final = {"initial": 0, "final": 1, "custom": 2}
_FSW_FAULT: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "FAULT")
_FSW_STANDBY: Final = dbc.enum_value("STATUS_FSW", "FSW_MODE", "STANDBY")
_READY: Final = dbc.enum_value("STATUS_PLANT", "PLANT_STATE", "READY")
_PLANT_FAULT: Final = dbc.enum_value("STATUS_PLANT", "PLANT_STATE", "FAULT")
_CYCLE_S: Final = float(dbc.cycle_time("SENSORS_IMU"))  # the loop's period (s)
_TUNER = {n: dbc.enum_value("STATUS_TUNER", "TUNER_STATE", n)
          for n in ("IDLE", "UPLOADING", "RUNNING", "DONE", "FAULT")}


#: how long a bench waits for the nodes' first heartbeats (their imports: seconds on a quiet host, over a
#: minute in a one-CPU guest on a loaded host; a node that exits ends the wait at once)
START_TIMEOUT_S: Final = 180.0
#: how often a start that takes long says so
START_SAY_EVERY_S: Final = 20.0

class SilError(BenchError):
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
    #: the run's FSW_TLM samples (exec, latency in µs; jitter in µs, the first cycle left out)
    samples: dict[str, list[float]] = field(default_factory=dict, repr=False)
    overruns: dict[str, int] = field(default_factory=dict)  # {"fsw": FSW_TLM_4, "plant": STATUS_PLANT}
    saturation: dict[str, Any] = field(default_factory=dict)  # the last FSW_TLM_5 of the run
    runs: list[dict[str, Any]] = field(default_factory=list)  # merge_runs: each run's summary
    #: what the run saw of the load (acldt_opt.bench.load.load_report): bus frames/s, late commands, faults grown
    load: dict[str, Any] = field(default_factory=dict)
    recording: dict[str, Any] = field(default_factory=dict)  # the bus recording, if any (acldt_opt.record.bus)
    #: what each receiver refused on the bus during the run (AUTH_FAIL, CONFLICTS, CTR_JUMPS), from the
    #: nodes' authenticated reports and the tuner's own telemetry check (docs/security.md)
    bus_security: dict[str, Any] = field(default_factory=dict)
    #: the table the flight software reports it flew (authenticated): {"crc", "version"}
    table_flown: dict[str, Any] | None = None
    #: what the plant reports it flew (authenticated, PLANT_REPORT_2): {"crc"} (plant_sim.vehicle.flown_crc)
    vehicle_flown: dict[str, Any] | None = None
    #: real time: what the host did to the guest during the run (acldt_opt.bus_host.host_watch.host_during)
    host: dict[str, Any] = field(default_factory=dict)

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
                "node_faults": self.node_faults, "timing": self.timing, "saturation": self.saturation,
                "wall_s": self.wall_s, "load": self.load, "bus_security": self.bus_security,
                "table_flown": self.table_flown, "vehicle_flown": self.vehicle_flown,
                **({"host": self.host} if self.host else {}),
                **({"recording": self.recording} if self.recording else {}),
                **({"runs": self.runs} if self.runs else {})}

    def max_alpha_deg_hex(self) -> str | None:
        return None if self.max_alpha_deg is None else float.hex(self.max_alpha_deg)

    def summary(self) -> dict[str, Any]:
        """The run in one line of JSON (for a merged result's ``runs``)."""
        return {"valid": self.valid, "reason": self.reason, "cycles": self.cycles,
                "max_alpha_deg_hex": None if self.max_alpha_deg is None else float.hex(self.max_alpha_deg),
                "overruns": self.overruns, "saturation": self.saturation,
                "late_commands": self.load.get("late_commands"), "late_allowed": self.load.get("late_allowed"),
                **({"host": self.host} if self.host else {})}


def timing_of(samples: dict[str, list[float]], overruns: dict[str, int]) -> dict[str, Any]:
    """The real-time statistics of FSW_TLM samples (µs): cycle time, latency, period and |jitter|."""
    return {"exec_time_us": _stats(samples["exec"]), "latency_us": _stats(samples["latency"]),
            "period_us": _stats([1e4 + j for j in samples["jitter"]]),
            "abs_jitter_us": _stats([abs(j) for j in samples["jitter"]]), "overruns": dict(overruns)}


def merge_runs(results: Sequence[SilResult]) -> SilResult:
    """Back-to-back runs as one: valid if all are, cycles and overruns summed, Max α the largest,
    timing over every run's samples, the last run's counters and faults; ``runs`` lists each."""
    if len(results) == 1:
        return results[0]
    last = results[-1]
    alphas = [r.max_alpha_rad for r in results if r.max_alpha_rad is not None]
    samples = {k: [x for r in results for x in r.samples.get(k, [])] for k in ("exec", "latency", "jitter")}
    overruns = {k: sum(r.overruns.get(k, 0) for r in results) for k in ("fsw", "plant")}
    bad = next((r for r in results if not r.valid), None)
    frame_counts: Counter[str] = Counter()
    for r in results:
        frame_counts.update(r.frame_counts)
    return dataclasses.replace(
        last, valid=bad is None, reason=last.reason if bad is None else bad.reason,
        max_alpha_rad=max(alphas) if alphas else None, cycles=sum(r.cycles for r in results),
        frame_counts=dict(sorted(frame_counts.items())), wall_s=sum(r.wall_s for r in results),
        timing=timing_of(samples, overruns) if last.mode == "realtime" else None,
        samples=samples, overruns=overruns, runs=[r.summary() for r in results],
        load=merge_loads([r.load for r in results]) if all(r.load for r in results) else last.load,
        host=merge_hosts([r.host for r in results]) if all(r.host for r in results) else last.host)


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "mean": float(a.mean()), "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "min": float(a.min())}


#: the run's results, each awaited with its authenticator (by the run, not booked): the plant's
#: (SIM_RESULT_AUTH) and the flight software's report of what flew (FSW_REPORT_AUTH)
PLANT_RESULT_FRAMES: Final = (*covered("SIM_RESULT_AUTH"), "SIM_RESULT_AUTH")
FSW_REPORT_FRAMES: Final = ("FSW_REPORT", "FSW_REPORT_2", "FSW_REPORT_3", "FSW_REPORT_AUTH")
RESULT_FRAMES: Final = PLANT_RESULT_FRAMES + FSW_REPORT_FRAMES
#: what the tuner consumes during a run (lean: docs/bus.md, "The fast path"): the results, the
#: authenticated heartbeats (progress, fault counters, the counters a commit needs); real time adds the timing
#: telemetry with its authenticator. Everything else stays in the kernel (CAN_RAW_FILTER).
RUN_FRAMES: Final = RESULT_FRAMES + ("STATUS_FSW", "STATUS_PLANT", "STATUS_PLANT_AUTH", "SEC_STATUS", "SEC_STATUS_AUTH",
                                     "FAULTS_FSW", "FAULTS_PLANT")
REALTIME_FRAMES: Final = tuple(dbc.cycle_set_frames("FSW_TLM")) + ("FSW_TLM_MEAS", "FSW_TLM_AUTH")
#: the heartbeat fields that only grow while a node runs (a booked heartbeat is never replaced by an older one)
_GROWING: Final = ("CYCLE", "LOST", "STALE", "CRC_ERR", "CTR_ERR", "UNKNOWN_ID", "WRONG_DLC")
#: a RESET without both nodes' authenticated answer is sent again after this long (a lost or pushed-out one)
RESET_RESEND_S: Final = 1.0
#: the commit answers after which an upload is retried once (:meth:`TunerClient.upload`)
RETRY_REASONS: Final = ("NOT_AUTHENTICATED", "INCOMPLETE_TABLE", "STALE_FRESHNESS")
#: how long the tuner waits, after the plant's authenticated result, for the flight software's report
FSW_REPORT_WAIT_S: Final = 2.0
#: during a run the tuner takes what is queued, then sleeps this long when nothing is (one wake-up a batch)
BATCH_S: Final = 0.01
#: a batch reads the clock once every this many frames (the guest has no vDSO: a clock read is a
#: system call), so a flood keeps it at most this many frames past its deadline
DEADLINE_EVERY: Final = 64


def run_filters(mode: str, extra_ids: Iterable[int] = ()) -> list[dict]:
    """The kernel receive filters of a lean tuner during a run in ``mode`` (and ``extra_ids``, the
    frames its listeners need)."""
    names = RUN_FRAMES + (REALTIME_FRAMES if mode == "realtime" else ())
    return exact_filters(sorted({dbc.frame_id(n) for n in names} | set(extra_ids)))


def listener_ids(listeners: Sequence[can.Listener]) -> frozenset[int] | None:
    """The frame identifiers ``listeners`` need (their ``frame_ids``); None if one needs every frame."""
    ids: set[int] = set()
    for listener in listeners:
        want = getattr(listener, "frame_ids", None)
        if want is None:
            return None
        ids |= set(want)
    return frozenset(ids)


class TunerClient:
    """The tuner on one bus: upload, run control, result collection. Counts every frame it sees.

    :param watch_all: receive every frame during a run (E2E statistics and counts of the whole
        bus). Otherwise (lean) a run lets through the kernel only what the tuner consumes
        (:func:`run_filters`) and what the listeners need. Either way a run takes the frames in
        batches every :data:`BATCH_S` (one wake-up, not one a frame): on the guest's one CPU the
        tuner then costs the nodes little at their deadlines (docs/bus.md).
    :param listeners: also hear the frames received and sent. A listener that needs only some
        frames says so with a ``frame_ids`` attribute (the identifiers; e.g. the bus evaluator's α
        history, TRUTH_1 and TRUTH_2); one without it (the bus → Rerun recorder) hears every frame
        with its kernel receive time, and the run is then watch-all. Every frame a lean run lets
        through reaches every listener; each keeps what it needs.
    """

    def __init__(self, bus: can.BusABC, *, key: bytes | KeyRing | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 listeners: Sequence[can.Listener] = (), watch_all: bool = True) -> None:
        self.bus = bus
        self.listeners = list(listeners)
        #: the identifiers the listeners need during a run (None: every frame)
        self.listen_ids = listener_ids(self.listeners)
        self.watch_all = watch_all or self.listen_ids is None
        # a listener of every frame (a recording) gets each one's kernel receive time, as python-can gives it
        self.io = FrameIO(bus, timestamps=self.listen_ids is None)
        self._batch_s = 0.0  # > 0 during a run
        bus_config.enlarge_receive_buffer(bus)
        #: the bench key (None: the key file's ring); the tuner takes the file's newest key at each RESET
        #: and when the nodes have started (docs/security.md, key rotation)
        self.keys = as_ring(key) if key is not None else KeyRing(default_key_path())
        self.clock = clock
        self._bus_frames = interface_frames(bus)  # every frame on the interface (bus load), where counted
        self.tx = dbc.Encoder()
        self.rx = dbc.Receiver(None)  # check every frame on the bus (E2E statistics)
        self.counts: Counter[str] = Counter()
        self.errors: dict[str, Counter[str]] = {}
        #: the nodes' last authenticated heartbeats (STATUS_*, FAULTS_*), frame name → signals
        self.status: dict[str, dict] = {}
        self.txn = 0
        #: the flight software's last accepted freshness value and table version (from SEC_STATUS)
        self.fsw_freshness: int | None = None
        self.fsw_version = 0
        #: the vehicle the plant is to fly (plant_sim.vehicle.flown_crc; None: not checked): a run whose
        #: authenticated result names another is refused (:meth:`expect_vehicle`)
        self.vehicle_crc: int | None = None
        self._sent_freshness = 0
        #: the heartbeats awaiting their authenticator: the flight software's (SEC_STATUS_AUTH, bound to the
        #: counter SEC_STATUS tells) and the plant's (STATUS_PLANT_AUTH, bound to the last command it obeyed)
        self._beats = {"FSW": secoc.ReportCheck(self.keys, "SEC_STATUS_AUTH"),
                       "PLANT": secoc.ReportCheck(self.keys, "STATUS_PLANT_AUTH")}
        #: the freshness value each node's booked heartbeat is bound to (None: none booked)
        self.beat_epoch: dict[str, int | None] = {"FSW": None, "PLANT": None}
        self.plant_beats = 0  # authenticated plant heartbeats booked (a run's progress)
        self._cmd_fv = 0  # the freshness value of the last command sent: the plant's heartbeats are bound to it
        #: the last freshness value the flight software is known to have used up (a commit's answer;
        #: None before the first): a SEC_STATUS more than FRESHNESS_WINDOW above it is not believed
        self._accepted_freshness: int | None = None
        self.unbelieved_sec_status = 0  # SEC_STATUS frames so refused (forged: docs/security.md)
        self._run_fv = 0  # the freshness value of the last START: the plant's result is bound to it
        #: real time: the host's timeline of the guest's stalls (written on the host: docs/timing.md TIME-11)
        self.host_timeline: str | None = os.environ.get(HOST_TIMELINE_ENV)
        self._tuner_state = _TUNER["IDLE"]
        self._evaluations = 0
        self._tlm: dict[str, list[float]] = {"exec": [], "latency": [], "jitter": []}
        self._overruns = 0
        #: the timing telemetry of a run, used only once FSW_TLM_AUTH vouches for its cycle
        self.tlm_auth = CycleVerifier(self.keys, "FSW_TLM_AUTH")
        #: the tuner's book-keeping, one port per frame the DBC has TUNER receive (docs/bus.md BUS-23); the
        #: watch-all receiver also hands it the other nodes' frames: counted in ports.unhandled, no state
        self.ports = InputPorts("TUNER", {
            **{n: (lambda g, c=beat: c.add(g.name, g.payload)) for beat in self._beats.values() for n in beat.frames},
            "SEC_STATUS_AUTH": self._book_sec_status, "STATUS_PLANT_AUTH": self._book_plant_status,
            **{n: lambda g: self.tlm_auth.offer(g.name, g.values, g.payload)  # a candidate until FSW_TLM_AUTH
               for n in (*dbc.cycle_set_frames("FSW_TLM"), "FSW_TLM_MEAS")},
            "FSW_TLM_AUTH": self._tlm_auth,
        }, ignored={**{n: "the listeners' (the recorder, the bus evaluator's α history)"
                       for n in (*dbc.cycle_set_frames("TRUTH"), "TRUTH_AUTH")},
                    **{n: "awaited by the step that sent its request (_ack, _answers; MeasureClient.arm)"
                       for n in ("PARAM_ACK", "PARAM_ACK_AUTH", "MEAS_ACK", "MEAS_ACK_AUTH", "MEAS_PLANT_ACK",
                                 "MEAS_PLANT_ACK_AUTH")},
                    **{n: "the run's result, awaited by _await_result" for n in RESULT_FRAMES}},
            receiver=self.rx)
    # ------------------------------------------------------------------ receiving

    def _pump(self, deadline: float, until: Callable[[dbc.Received], bool] | None = None) -> dbc.Received | None:
        """Receive and book-keep frames until ``deadline``; return the first one ``until`` accepts.

        During a run, take the frames queued, and sleep a batch period when none is (no wake-up per
        frame). The deadline is checked every :data:`DEADLINE_EVERY` frames: a bus flooded faster
        than the tuner drains it never keeps it past its deadline (docs/security.md SEC-11; the flood
        test of tests/test_security.py)."""
        while True:
            now = self.clock()
            if now >= deadline:
                return None
            if self._batch_s:
                # what is queued first: a caller that returned on one frame (each TRUTH_1 of a run)
                # takes the rest at once, not one a batch period (that paced a 1.2 s lockstep run to 6.8 s)
                taken = 0
                while (msg := self.io.recv(0.0)) is not None:
                    got = self._take(msg)
                    if got is not None and until is not None and until(got):
                        return got
                    taken += 1
                    if taken % DEADLINE_EVERY == 0 and self.clock() >= deadline:
                        return None
                time.sleep(min(self._batch_s, max(deadline - self.clock(), 0.0)))  # queue empty: one batch period
                continue
            msg = self.io.recv(min(deadline - now, 0.1))
            if msg is None:
                continue
            got = self._take(msg)
            if got is not None and until is not None and until(got):
                return got

    @property
    def run_freshness(self) -> int:
        """The freshness value of the last START: every authenticated frame of that run is bound to it."""
        return self._run_fv

    def own_counters(self) -> dict[str, AuthCounters]:
        """The tuner side's authentication counters of the run, by who checked (the verdict's and
        ``bus_security``'s: any conflict or failed authenticator makes the run invalid). Here the
        timing telemetry's check (FSW_TLM_AUTH); a subclass that checks more adds its own."""
        return {"tuner": self.tlm_auth.counters}

    def _take(self, msg: Any) -> dbc.Received | None:
        """Check, count and book-keep one received frame; the frame if its values may be used."""
        for listener in self.listeners:
            listener.on_message_received(msg)
        got = self.rx.check(msg)
        name = got.name or f"0x{got.frame_id:03X}"
        self.counts[name] += 1
        if got.status not in (dbc.FrameCheck.OK, dbc.FrameCheck.IGNORED):
            self.errors.setdefault(name, Counter())[got.status.value] += 1
        if got.accepted and got.values is not None:
            self._book(got)
            return got
        return None

    def _await_sec_status(self, timeout: float) -> bool:
        """Receive until an authenticated SEC_STATUS is booked (True) or ``timeout`` passes."""
        self._pump(self.clock() + timeout, lambda g: g.name == "SEC_STATUS_AUTH" and self.fsw_freshness is not None)
        return self.fsw_freshness is not None

    def wait_for(self, name: str, timeout: float) -> dbc.Received | None:
        """Receive (and book-keep) until a frame ``name`` is accepted; None after ``timeout`` seconds."""
        return self._pump(self.clock() + timeout, lambda g: g.name == name)

    def _book(self, got: dbc.Received) -> None:
        """Book-keep one accepted frame: its input port (subclasses add to it)."""
        self.ports.dispatch(got)

    def _book_beat(self, node: str, found: dict[str, bytes], epoch: int) -> bool:
        """Book ``node``'s authenticated heartbeat (frame name → payload) bound to freshness ``epoch``,
        unless it is older than the one booked: of an earlier epoch, or in the same one with a cycle or
        a fault counter below the booked (a replay of the node's own earlier heartbeat)."""
        new = {n: {k: x for k, x in dbc.decode(n, p).items() if not k.startswith("E2E_")} for n, p in found.items()}
        booked = self.beat_epoch[node]
        if booked is not None and (epoch < booked or epoch == booked and any(
                int(v[k]) < int(self.status.get(n, {}).get(k, 0)) for n, v in new.items() for k in _GROWING if k in v)):
            return False
        self.status.update(new)
        self.beat_epoch[node] = epoch
        return True

    def _book_plant_status(self, got: dbc.Received) -> None:
        """STATUS_PLANT_AUTH: the plant's heartbeat, booked only when authenticated for the last command sent."""
        found = self._beats["PLANT"].auth(int(got.values["AUTH_MAC"]), self._cmd_fv)  # type: ignore[index]
        if found is not None and self._book_beat("PLANT", found, self._cmd_fv):
            self.plant_beats += 1

    def _book_sec_status(self, got: dbc.Received) -> None:
        """SEC_STATUS_AUTH: the flight software's heartbeat and counters, from the frames it vouches for
        only (a forged SEC_STATUS never moves the tuner's freshness, a forged STATUS_FSW or FAULTS_FSW is
        never booked: docs/security.md)."""
        found = self._beats["FSW"].auth(int(got.values["AUTH_MAC"]))  # type: ignore[index]
        if found is None:
            return
        v = dbc.decode("SEC_STATUS", found["SEC_STATUS"])
        fresh = int(v["FRESHNESS"])
        if self._accepted_freshness is not None and fresh > self._accepted_freshness + FRESHNESS_WINDOW:
            # beyond any counter the flight software can have reached since the last commit the tuner
            # saw it accept (a second line of defence behind SEC_STATUS_AUTH: docs/security.md)
            self.unbelieved_sec_status += 1
            return
        self._book_beat("FSW", found, fresh)
        if fresh >= (self.fsw_freshness or 0):
            # counters only grow: an older SEC_STATUS still queued never undoes a commit's
            self.fsw_freshness, self.fsw_version = fresh, int(v["TABLE_VERSION"])

    def _tlm_auth(self, got: dbc.Received) -> None:
        """FSW_TLM_AUTH: the cycle's telemetry it vouches for (FSW_TLM_1 carries the cycle, the others its
        low bits: :meth:`bus_defs.cycle_auth.CycleVerifier.offer`) is booked; nothing before."""
        v = got.values
        assert v is not None
        released = self.tlm_auth.auth(int(v["CYCLE"]), int(v["AUTH_MAC"]), int(v["MEAS"]))
        if released is not None:
            self._tlm_released(int(v["CYCLE"]), {n: dbc.decode(n, p) for n, p in released.items()})

    def _tlm_released(self, cycle: int, tlm: Mapping[str, Mapping[str, Any]]) -> None:
        """An authenticated cycle's telemetry (frame name → signals): its timing (exec, latency, jitter,
        overruns); a subclass books more of it (the measurement's recorder)."""
        self._tlm["exec"].append(float(tlm["FSW_TLM_1"]["EXEC_TIME"]))
        self._tlm["latency"].append(float(tlm["FSW_TLM_6"]["LATENCY"]))
        self._tlm["jitter"].append(float(tlm["FSW_TLM_4"]["JITTER"]))
        self._overruns = int(tlm["FSW_TLM_4"]["OVERRUNS"])

    @staticmethod
    def _saturation_of(v: Any) -> dict[str, Any]:
        """The saturation digest of FSW_REPORT_3 (the run's, authenticated) as the result shows it."""
        first, mask = int(v["SAT_FIRST"]), int(v["SAT_MASK"])
        return {"total": int(v["SAT_TOTAL"]), "first": dbc.enum_label("FSW_REPORT_3", "SAT_FIRST", first),
                "signals": [dbc.enum_label("FSW_REPORT_3", "SAT_FIRST", i + 1)
                            for i in range(mask.bit_length()) if mask >> i & 1]}

    def _transmit(self, msg: can.Message) -> None:
        self.bus.send(msg)
        if self.listeners:
            msg.timestamp = time.time()  # what the bus's receivers stamp it with
            for listener in self.listeners:
                listener.on_message_received(msg)

    def _send(self, name: str, values: dict) -> None:
        self._transmit(self.tx.message(name, values))

    def _tuner_status(self, state: str) -> None:
        self._tuner_state = _TUNER[state]
        self._send("STATUS_TUNER", {"TUNER_STATE": self._tuner_state, "PARAM_TXN": self.txn & 0xFF,
                                    "EVALUATIONS": min(self._evaluations, 65535)})
        self._send("FAULTS_TUNER", self.rx.faults.as_signals())

    # ------------------------------------------------------------------ steps

    key = property(lambda self: self.keys.current, doc="the key every MAC the tuner makes or checks uses now")

    def wait_nodes(self, timeout: float = START_TIMEOUT_S, *, exited: Callable[[], str | None] | None = None,
                   say: Callable[[str], None] | None = None) -> None:
        """Wait for a heartbeat of the flight software and of the plant (nodes just started: they
        have read the key file's newest key, which the tuner then takes too), then for the flight
        software's authenticated one (a forged heartbeat does not stand for a node that is not up yet;
        the plant's answer is authenticated at the RESET).

        A node's start is mostly its imports: seconds on a quiet host, a minute or more in a guest on a
        loaded one. ``exited()`` (the nodes' processes: what ended, or None) ends the wait at once when
        a node is gone; ``say`` is told every :data:`START_SAY_EVERY_S` that the wait goes on."""
        start = self.clock()
        deadline, next_say = start + timeout, start + START_SAY_EVERY_S
        seen: set[str] = set()
        missing = {"STATUS_FSW": "flight software", "STATUS_PLANT": "plant"}
        while seen != {"STATUS_FSW", "STATUS_PLANT"}:
            gone = exited() if exited is not None else None
            if gone is not None:
                raise SilError(f"{gone} before its first heartbeat (its output above says why)")
            now = self.clock()
            if now >= deadline:
                raise SilError("no heartbeat from the "
                               f"{' and the '.join(missing[m] for m in sorted(set(missing) - seen))} "
                               f"within {timeout:g} s")
            if say is not None and now >= next_say:
                waiting = " and the ".join(missing[m] for m in sorted(set(missing) - seen))
                say(f"still waiting for the {waiting} to start ({now - start:.0f} s; host load "
                    f"{os.getloadavg()[0]:.1f})")
                next_say += START_SAY_EVERY_S
            got = self._pump(min(deadline, now + 1.0), lambda g: g.name in ("STATUS_FSW", "STATUS_PLANT"))
            if got is not None:
                assert got.name is not None
                seen.add(got.name)
        self.keys.adopt_newest()
        if self.fsw_freshness is None and not self._await_sec_status(max(deadline - self.clock(), 0.0)):
            raise SilError(f"no authenticated heartbeat from the flight software within {timeout:g} s "
                           "(is it running with the same bench key?)")

    def _ack(self, of: str, index: int, timeout: float) -> dict:
        want = dbc.enum_value("PARAM_ACK", "ACK_OF", of)
        got = self._pump(self.clock() + timeout,
                         lambda g: g.name == "PARAM_ACK" and int(g.values["ACK_OF"]) == want  # type: ignore[index]
                         and int(g.values["PARAM_INDEX"]) == index and int(g.values["PARAM_TXN"]) == self.txn)  # type: ignore[index]
        if got is None:
            raise SilError(f"no PARAM_ACK for {of} {index} (txn {self.txn}) within {timeout:g} s")
        return dict(got.values)  # type: ignore[arg-type]

    def _answers(self, want: Mapping[str, Callable[[bytes], int]], timeout: float,
                 keep: Callable[[dbc.Received], bool] = lambda _: True) -> tuple[dict[str, bytes], int]:
        """The answers ``want`` names (PARAM_ACK, MEAS_ACK, MEAS_PLANT_ACK → the MAC of a payload its
        authenticator must carry), each only as its authenticator (the DBC's: PARAM_ACK_AUTH, …) vouches
        for it: the last few answers ``keep`` accepts are kept (:class:`bus_defs.secoc.AnswerCheck`), so
        that a forged answer before the genuine one is skipped (docs/security.md). Returns the payloads
        authenticated within ``timeout`` (by answer frame) and how many authenticators vouched for none
        (forged, or the answer to another request)."""
        checks = {name: secoc.AnswerCheck() for name in want}
        auths = {authenticator_of(name): name for name in want}
        found: dict[str, bytes] = {}

        def until(g: dbc.Received) -> bool:
            if g.name in checks and keep(g):
                checks[g.name].add(g.payload)
            elif g.name in auths and (name := auths[g.name]) not in found:
                got = checks[name].auth(int(g.values["AUTH_MAC"]), want[name])  # type: ignore[index]
                if got is not None:
                    found[name] = got
            return len(found) == len(want)

        self._pump(self.clock() + timeout, until)
        return found, sum(c.refused for c in checks.values())

    def _commit_answer(self, freshness: int, timeout: float) -> dict:
        """The PARAM_ACK answering the commit sent with ``freshness``, as its PARAM_ACK_AUTH vouches
        for it (a forged "COMMIT OK" before the genuine answer is skipped; docs/security.md)."""
        want = dbc.enum_value("PARAM_ACK", "ACK_OF", "COMMIT")
        found, refused = self._answers(  # an answer is bound to the commit by its authenticator, not its transaction
            {"PARAM_ACK": lambda p: secoc.param_ack_mac(self.key, freshness, p)}, timeout,
            keep=lambda g: int(g.values["ACK_OF"]) == want)  # type: ignore[index]
        if "PARAM_ACK" not in found:
            forged = f" ({refused} forged answers refused)" if refused else ""
            raise SilError(f"no authenticated PARAM_ACK for the commit (txn {self.txn}) within {timeout:g} s{forged}")
        return dict(dbc.decode("PARAM_ACK", found["PARAM_ACK"]))

    def send_param(self, index: int, value: float, *, strict: bool = True) -> None:
        """One PARAM_SET of the current transaction (``strict=False`` lets ±inf through)."""
        values = {"PARAM_TXN": self.txn, "PARAM_INDEX": index, dbc.param_signal(index): value}
        payload = (self.tx.encode("PARAM_SET", values) if strict
                   else dbc.encode("PARAM_SET", values, counter=self.tx.next_counter("PARAM_SET"), strict=False))
        self._transmit(dbc.can_message("PARAM_SET", payload))

    def set_param(self, index: int, value: float, *, timeout: float = 10.0, strict: bool = True,
                  attempts: int = 3) -> str:
        """PARAM_SET and wait for its ACK; return the reason label (``OK`` on ACK).

        A PARAM_SET the flight software never saw is sent again, with the next E2E counter, up to
        ``attempts`` times within ``timeout``: a frame someone else put on the bus may have taken the
        counter value the receiver expected, and the receiver drops a repeat without an answer. A SET
        is idempotent (the same value into the same slot of the same transaction), so resending is safe.
        """
        per_try = timeout / attempts
        for attempt in range(1, attempts + 1):
            self.send_param(index, value, strict=strict)
            try:
                ack = self._ack("SET", index, per_try)
            except SilError:
                if attempt == attempts:
                    raise SilError(f"no PARAM_ACK for SET {index} (txn {self.txn}) after {attempts} attempts "
                                   f"within {timeout:g} s") from None
                continue
            return dbc.enum_label("PARAM_ACK", "REASON", int(ack["REASON"]), strict=False)  # E2E only
        raise AssertionError("unreachable")  # pragma: no cover

    def security_counters(self, timeout: float = 10.0) -> tuple[int, int]:
        """The flight software's (freshness, table version), waiting for an authenticated SEC_STATUS
        if none seen."""
        if self.fsw_freshness is None and not self._await_sec_status(timeout):
            raise SilError(f"no authenticated SEC_STATUS from the flight software within {timeout:g} s "
                           "(is it running with the same bench key?)")
        assert self.fsw_freshness is not None
        return self.fsw_freshness, self.fsw_version

    def commit(self, values: Sequence[float], *, version: int | None = None, rollback: bool = False,
               freshness: int | None = None, mac: int | None = None, timeout: float = 10.0) -> tuple[str, int]:
        """PARAM_COMMIT + PARAM_AUTH of the staged ``values``; return (reason label, FSW's CRC).

        Freshness: one above the larger of the flight software's (SEC_STATUS) and the last one sent;
        version: one above the active one; the MAC with the key. Each may be given (tests)."""
        fsw_fresh, fsw_version = self.security_counters(timeout)
        if freshness is None:
            freshness = self.next_freshness()
        if version is None:
            version = fsw_version + 1
            if version > 0xFFFF:
                version, rollback = 1, True  # the numbering restarts, authenticated
        count = len(values)
        if mac is None:
            mac = commit_mac(self.key, freshness=freshness, version=version, count=count, rollback=rollback,
                             values=values)
        self._send("PARAM_COMMIT", {"PARAM_COUNT": count, "ROLLBACK": int(rollback), "TABLE_VERSION": version,
                                    "FRESHNESS": freshness})
        self._send("PARAM_AUTH", {"AUTH_MAC": mac})
        ack = self._commit_answer(freshness, timeout)
        reason = dbc.enum_label("PARAM_ACK", "REASON", int(ack["REASON"]))
        if reason not in ("NOT_IN_STANDBY", "INCOMPLETE_TABLE", "NOT_AUTHENTICATED", "STALE_FRESHNESS"):
            self.fsw_freshness = max(self.fsw_freshness or 0, freshness)  # used up by the flight software
            self._accepted_freshness = max(self._accepted_freshness or 0, freshness)
            if reason == "OK":
                self.fsw_version = version
        return dbc.enum_label("PARAM_ACK", "REASON", int(ack["REASON"])), int(ack["TABLE_CRC"])

    def new_transaction(self) -> int:
        self.txn = (self.txn % 255) + 1
        return self.txn

    def upload(self, table: ParamTable, *, timeout: float = 10.0) -> int:
        """Upload a complete table and commit it; its CRC once the flight software's authenticated
        answer (PARAM_ACK with PARAM_ACK_AUTH) says the table is active.

        The PARAM_SET answers are E2E only: they pace the upload and decide nothing (a forged refusal
        neither ends it nor, with a value outside the table, breaks it); a value the flight software
        really refused shows in the commit's answer (INCOMPLETE_TABLE). A commit answered
        :data:`RETRY_REASONS` — the staged table disturbed by a PARAM_SET someone else put on the
        bus (E2E only: docs/security.md), or a freshness value taken from a replayed SEC_STATUS — is
        retried once: the whole table staged again in a new transaction, committed with a new
        freshness value (after STALE_FRESHNESS, once an authenticated SEC_STATUS tells a counter at
        least the refused value)."""
        self._tuner_status("UPLOADING")
        values = [getattr(table, p.name) for p in PARAMS]
        crc = dbc.param_table_crc(values)
        first = ""
        while True:
            self.new_transaction()
            refused = {spec.name: reason for spec, value in zip(PARAMS, values, strict=True)
                       if (reason := self.set_param(spec.index, value, timeout=timeout)) != "OK"}
            reason, echoed = self.commit(values, timeout=timeout)
            if reason not in RETRY_REASONS or first or not self._may_retry(reason, timeout):
                break
            first = reason
        if reason != "OK":
            again = (f" after one retry (the first commit was {first}: the whole table was staged again in a new "
                     "transaction)") if first else ""
            sets = "; PARAM_SET answers (E2E only) refused " + ", ".join(
                f"{n}: {r}" for n, r in refused.items()) if refused else ""
            raise SilError(f"PARAM_COMMIT refused: {reason}{again}{sets}")
        if echoed != crc:
            raise SilError(f"PARAM_COMMIT acknowledged with CRC 0x{echoed:08X}, sent 0x{crc:08X}")
        return crc

    def _may_retry(self, reason: str, timeout: float) -> bool:
        """Whether a commit answered ``reason`` may be retried: always, but a STALE_FRESHNESS only once an
        authenticated SEC_STATUS tells a counter at least the refused value (the tuner started from an
        older one, replayed; a value refused beyond the window is not retried)."""
        if reason != "STALE_FRESHNESS":
            return True
        refused = self._sent_freshness
        if (self.fsw_freshness or 0) < refused:
            self._pump(self.clock() + timeout, lambda g: (self.fsw_freshness or 0) >= refused)
        return (self.fsw_freshness or 0) >= refused

    def next_freshness(self) -> int:
        """One above the larger of the flight software's (SEC_STATUS; waited for up to 1 s if none
        seen yet) and the last one this tuner sent. Once a commit has been accepted, a SEC_STATUS more
        than FRESHNESS_WINDOW above its freshness value is not believed (:meth:`_book_sec_status`)."""
        if self.fsw_freshness is None:
            self._await_sec_status(1.0)
        fresh = max(self.fsw_freshness or 0, self._sent_freshness) + 1
        if fresh > 0xFFFFFFFF:
            raise SilError("the freshness value is exhausted: re-key the bench (docs/security.md)")
        self._sent_freshness = fresh
        return fresh

    def sim_ctrl(self, cmd: str, *, mode: str = "lockstep", case: int = 1, point: str = "custom",
                 noise: bool = True, seed: int = 1) -> int:
        """An authenticated command: SIM_CTRL, SIM_CTRL_FV, SIM_CTRL_AUTH; returns its freshness value."""
        msg = self.tx.message("SIM_CTRL", {"CMD": _CMD[cmd], "SIM_MODE": _MODES[mode], "NOISE": int(noise),
                                           "POINT": _POINTS[point], "CASE_NUM": case, "CONDITION": 0, "SEED": seed})
        fresh = self.next_freshness()
        if cmd == "RESET":  # the nodes take a rotated key at a RESET authenticated with it
            self.keys.adopt_newest()
        self._transmit(msg)
        self._send("SIM_CTRL_FV", {"FRESHNESS": fresh})
        self._send("SIM_CTRL_AUTH", {"AUTH_MAC": secoc.ctrl_mac(self.key, fresh, bytes(msg.data))})
        self._cmd_fv = fresh
        if cmd == "START":
            self._run_fv = fresh
            self.tlm_auth.start(fresh)
        return fresh

    def reset(self, *, case: int, point: str, mode: str, noise: bool, seed: int, timeout: float = 10.0) -> None:
        """SIM_CTRL RESET, and wait for both nodes' authenticated answers: the plant's heartbeat bound to
        the RESET, READY with what was loaded; the flight software's counter at the RESET's freshness
        value (when the tuner knows a flight software: its authenticated SEC_STATUS). A RESET not so
        answered within :data:`RESET_RESEND_S` (lost, or pushed out of a node's command gate by forged
        frames) is sent again, with a new freshness value, until ``timeout``."""
        deadline = self.clock() + timeout
        while True:
            fresh = self.sim_ctrl("RESET", mode=mode, case=case, point=point, noise=noise, seed=seed)
            if self._reset_answered(fresh, case) or self._pump(
                    min(self.clock() + RESET_RESEND_S, deadline), lambda g, f=fresh: self._reset_answered(f, case)):
                break
            if self.clock() >= deadline:
                raise SilError(self._reset_refused(fresh, timeout))
        if int(self.status["STATUS_PLANT"]["PLANT_STATE"]) != _READY:
            raise SilError("the plant refused the RESET (state FAULT; see its log)")

    def _reset_answered(self, fresh: int, case: int) -> bool:
        """Whether both nodes answered the RESET sent with ``fresh`` (authenticated heartbeats)."""
        plant = self.status.get("STATUS_PLANT", {})
        state = int(plant.get("PLANT_STATE", -1))  # FAULT: a condition it does not fly, nothing loaded (CASE_NUM 0)
        return (self.beat_epoch["PLANT"] == fresh
                and (state == _PLANT_FAULT or state == _READY and int(plant.get("CASE_NUM", -1)) == case)
                and (self.beat_epoch["FSW"] is None or (self.fsw_freshness or 0) >= fresh))

    def _reset_refused(self, fresh: int, timeout: float) -> str:
        if self.beat_epoch["PLANT"] == fresh:
            return (f"the flight software did not take the RESET within {timeout:g} s (no authenticated "
                    "heartbeat with its freshness value; see its log)")
        return (f"the plant did not report READY within {timeout:g} s of RESET (no authenticated answer): it "
                "refuses run control whose freshness value it has already passed, which happens when its counter "
                "file ($ACLDT_PLANT_STATE, default plant_freshness.json beside the key: `acldt key path`) ran "
                "ahead of the flight software's ($ACLDT_FSW_STATE) — e.g. after runs with another counter file; "
                "use the same pair of files, or remove both (docs/security.md, limits)")

    def run(self, *, mode: str, table_crc: int, progress_timeout: float = 20.0,
            total_timeout: float = 600.0, progress: Callable[[str], None] | None = None,
            max_late_fraction: float = MAX_LATE_FRACTION) -> SilResult:
        """START, then collect frames until SIM_RESULT, an FSW FAULT, or no progress; ``progress``
        hears every 100th cycle. In real time a run with more than ``max_late_fraction`` of its
        commands late is invalid, and an invalid run's reason says what load it saw
        (:mod:`acldt_opt.bench.load`)."""
        self.counts.clear()
        self.errors.clear()
        self._tlm = {"exec": [], "latency": [], "jitter": []}
        self._tuner_state = _TUNER["RUNNING"]
        before = self.bus.filters
        if not self.watch_all:  # in the kernel on SocketCAN
            assert self.listen_ids is not None
            self.bus.set_filters(run_filters(mode, self.listen_ids))
        self._batch_s = BATCH_S  # one wake-up a batch period, also when hearing every frame
        try:
            return self._run(mode, table_crc, progress_timeout, total_timeout, progress, max_late_fraction)
        finally:
            self._batch_s = 0.0
            if not self.watch_all:
                self.bus.set_filters(before)

    def _run(self, mode: str, table_crc: int, progress_timeout: float, total_timeout: float,
             progress: Callable[[str], None] | None, max_late_fraction: float) -> SilResult:
        probe = LoadProbe.take(self._bus_frames, self.status, self.clock)
        start, wall_start = self.clock(), time.time()
        self.sim_ctrl("START", mode=mode)
        ends = self._await_result(start, progress_timeout, total_timeout, progress)
        wall = self.clock() - start
        host = host_during(self.host_timeline, wall_start, time.time()) if mode == "realtime" else {}
        # Let the nodes' next heartbeats (their final fault counters: diagnostics) arrive, then say we are done.
        self._pump(self.clock() + 0.25)
        plant = ends.plant_report or {}
        late = int(plant.get("LATE_CMDS", 0))  # inside the authenticated result, never a status frame's
        # the late commands allowed: a fraction of the cycles the authenticated result says ran, never a heartbeat's
        load = load_report(probe, LoadProbe.take(self._bus_frames, self.status, self.clock), late_commands=late,
                           cycles=ends.cycles, tuner_frames=sum(self.counts.values()),
                           max_late_fraction=max_late_fraction)
        own = self.own_counters()
        valid, reason = ends.verdict(table_crc, self.fsw_version, own, self.vehicle_crc)
        if mode == "realtime":
            late_at = late_spans(ends.beats, total=late, cycles=ends.cycles, t0=wall_start, period_s=_CYCLE_S)
            valid, reason = judge(valid, reason, load, host, late_at)
        self._evaluations += 1
        self._tuner_status("DONE" if valid else "FAULT")
        samples = {"exec": list(self._tlm["exec"]), "latency": list(self._tlm["latency"]),
                   "jitter": list(self._tlm["jitter"][1:])}  # the first cycle has no period
        overruns = {"fsw": self._overruns, "plant": int(plant.get("OVERRUNS", 0))}
        fsw = ends.fsw_report or {}
        return SilResult(
            valid=valid, reason=reason, max_alpha_rad=ends.max_alpha if valid else (ends.max_alpha or None),
            cycles=ends.cycles, table_crc=table_crc, mode=mode, frame_counts=dict(sorted(self.counts.items())),
            e2e_errors={k: dict(c) for k, c in self.errors.items()},
            node_faults={n: dict(self.status[f"FAULTS_{n}"]) for n in ("FSW", "PLANT") if f"FAULTS_{n}" in self.status},
            timing=timing_of(samples, overruns) if mode == "realtime" else None, wall_s=wall,
            samples=samples, overruns=overruns, saturation=self._saturation_of(fsw) if "SAT_TOTAL" in fsw else {},
            load=load, bus_security=ends.security(own), table_flown=ends.table_flown(), host=host,
            vehicle_flown=None if ends.vehicle_crc is None else {"crc": f"0x{ends.vehicle_crc:08X}"},
            fsw_mode=dbc.enum_label("FSW_REPORT", "FSW_MODE", int(fsw["FSW_MODE"])) if "FSW_MODE" in fsw else "?")

    def _await_result(self, start: float, progress_timeout: float, total_timeout: float,
                      progress: Callable[[str], None] | None) -> RunEnd:
        """The run just started, as its authenticated reports tell it: the plant's result
        (SIM_RESULT_AUTH over SIM_MAX_ALPHA, SIM_RESULT, PLANT_REPORT) and the flight software's report
        of what flew (FSW_REPORT_AUTH), both bound to this START. Returns at both, at the flight
        software's report of a FAULT, :data:`FSW_REPORT_WAIT_S` after the plant's result without
        the flight software's, or when no authenticated plant heartbeat of this run came for
        ``progress_timeout``."""
        end = start + total_timeout
        due = start + progress_timeout
        ends = RunEnd()
        plant = secoc.ReportCheck(self.keys, "SIM_RESULT_AUTH")  # forged frames between cannot hide the genuine
        fsw = secoc.ReportCheck(self.keys, "FSW_REPORT_AUTH")
        wanted = ("STATUS_PLANT_AUTH", *RESULT_FRAMES)
        beats = self.plant_beats
        while True:
            got = self._pump(min(due, end), lambda g: g.name in wanted)
            now = self.clock()
            if got is None:
                if ends.plant_report is not None:
                    ends.missing = f"no authenticated report from the flight software within {FSW_REPORT_WAIT_S:g} s " \
                                   "of the plant's result"
                elif now >= due:
                    ends.missing = f"no progress for {progress_timeout:g} s (plant or flight software silent)"
                else:
                    ends.missing = f"run exceeded {total_timeout:g} s"
                return ends
            v = got.values
            assert v is not None and got.name is not None
            if got.name == "STATUS_PLANT_AUTH":  # progress: the plant's heartbeat authenticated for this START
                if self.plant_beats == beats or self.beat_epoch["PLANT"] != self._run_fv:
                    continue
                beats = self.plant_beats
                if ends.plant_report is None:
                    due = now + progress_timeout
                k = int(self.status["STATUS_PLANT"]["CYCLE"])
                ends.beats.append((k, int(self.status["STATUS_PLANT"]["LATE_CMDS"]), time.time()))
                if progress is not None and k % 100 == 0 and k:
                    progress(f"cycle {k}")
            elif got.name in plant.frames:
                plant.add(got.name, got.payload)
            elif got.name in fsw.frames:
                fsw.add(got.name, got.payload)
            elif got.name == "SIM_RESULT_AUTH":
                if ends.plant_report is None and (found := plant.auth(int(v["AUTH_MAC"]), self._run_fv)) is not None:
                    ends.take_plant(found)
                    due = now + FSW_REPORT_WAIT_S
            elif got.name == "FSW_REPORT_AUTH":
                if ends.fsw_report is None and (found := fsw.auth(int(v["AUTH_MAC"]), self._run_fv)) is not None:
                    ends.take_fsw(found)
            ends.refused = plant.refused + fsw.refused
            if ends.fsw_report is not None and (ends.plant_report is not None or ends.fsw_faulted):
                return ends


@dataclass
class RunEnd:
    """What a run's authenticated reports say (:meth:`TunerClient._await_result`), and the verdict."""

    max_alpha: float | None = None
    alpha_checked: bool = False
    plant_valid: bool = False
    plant_state: str = "?"
    cycles: int = 0
    plant_report: dict[str, Any] | None = None
    fsw_report: dict[str, Any] | None = None
    refused: int = 0  # report authenticators that vouched for nothing (forged)
    missing: str = ""
    vehicle_crc: int | None = None  # what the plant says it flew (PLANT_REPORT_2, authenticated)
    #: the plant's authenticated heartbeats of the run: (cycle, late commands so far, wall-clock time received)
    beats: list[tuple[int, int, float]] = field(default_factory=list)

    def take_plant(self, found: dict[str, bytes]) -> None:
        check = dbc.decode("SIM_RESULT", found["SIM_RESULT"])
        self.alpha_checked = dbc.payload_crc32(found["SIM_MAX_ALPHA"]) == int(check["MAX_ALPHA_CRC"])
        self.max_alpha = float(dbc.decode("SIM_MAX_ALPHA", found["SIM_MAX_ALPHA"])["MAX_ALPHA"])
        self.plant_valid = bool(check["VALID"])
        self.plant_state = dbc.enum_label("SIM_RESULT", "PLANT_STATE", int(check["PLANT_STATE"]))
        self.cycles = int(check["CYCLES"])
        self.plant_report = dict(dbc.decode("PLANT_REPORT", found["PLANT_REPORT"]))
        self.vehicle_crc = int(dbc.decode("PLANT_REPORT_2", found["PLANT_REPORT_2"])["VEHICLE_CRC"])

    def take_fsw(self, found: dict[str, bytes]) -> None:
        self.fsw_report = {k: v for name, p in found.items() for k, v in dbc.decode(name, p).items()
                           if not k.startswith("E2E_")}

    @property
    def fsw_faulted(self) -> bool:
        return self.fsw_report is not None and int(self.fsw_report["FSW_MODE"]) == _FSW_FAULT

    def table_flown(self) -> dict[str, Any] | None:
        """The table the flight software says flew (authenticated), or None."""
        if self.fsw_report is None:
            return None
        return {"crc": f"0x{int(self.fsw_report['TABLE_CRC']):08X}", "version": int(self.fsw_report["TABLE_VERSION"])}

    def security(self, own: Mapping[str, AuthCounters]) -> dict[str, Any]:
        """What each receiver refused on the bus during the run: the nodes' authenticated counts, and
        ``own``, the tuner side's verifiers by who checked (``tuner``: its telemetry check, with the
        forged reports; a measurement's ``recorder``: :meth:`TunerClient.own_counters`)."""
        pick = ("AUTH_FAIL", "CONFLICTS", "CTR_JUMPS")
        out: dict[str, Any] = {who: {"AUTH_FAIL": c.auth_fail + (self.refused if who == "tuner" else 0),
                                     "CONFLICTS": c.conflicts + c.dropped, "CTR_JUMPS": c.ctr_jumps}
                               for who, c in own.items()}
        for who, rep in (("plant", self.plant_report), ("fsw", self.fsw_report)):
            out[who] = None if rep is None else {k: int(rep[k]) for k in pick}
        return out

    def verdict(self, table_crc: int, table_version: int, own: Mapping[str, AuthCounters],
                vehicle_crc: int | None = None) -> tuple[bool, str]:
        """(valid, reason): valid only with both authenticated reports, the committed table flown, the
        vehicle handed over flown (``vehicle_crc``, when given), the plant's run completed, Max α
        vouched for, and nothing refused on the bus by any receiver."""
        sec = self.security(own)
        attack = {who: c for who, c in sec.items() if c and (c["AUTH_FAIL"] or c["CONFLICTS"])}
        if attack:  # first: whatever else went wrong, the bus was attacked (or badly faulty)
            what = "; ".join(f"{who}: {c['CONFLICTS']} conflicting frames, {c['AUTH_FAIL']} failed authenticators"
                             for who, c in attack.items())
            return False, f"attack on the bus (frames without the key): {what}"
        if self.fsw_faulted:
            return False, "flight software in FAULT (its authenticated report)"
        if self.plant_report is None:
            return False, self.missing or "no authenticated result from the plant"
        if not self.plant_valid:
            return False, f"plant reports the run invalid ({self.plant_state})"
        if self.fsw_report is None:
            return False, self.missing or "no authenticated report from the flight software"
        if not self.alpha_checked:
            return False, "SIM_MAX_ALPHA does not match SIM_RESULT.MAX_ALPHA_CRC"
        crc, version = int(self.fsw_report["TABLE_CRC"]), int(self.fsw_report["TABLE_VERSION"])
        if crc != table_crc or (table_version and version != table_version):
            return False, (f"the table that flew (CRC 0x{crc:08X}, version {version}) is not the one committed "
                           f"(CRC 0x{table_crc:08X}, version {table_version}): result refused")
        if vehicle_crc is not None and self.vehicle_crc != vehicle_crc:
            return False, (f"the vehicle that flew (CRC 0x{self.vehicle_crc or 0:08X}) is not the one handed over "
                           f"(CRC 0x{vehicle_crc:08X}): result refused")
        jumps = {who: c["CTR_JUMPS"] for who, c in sec.items() if c and c["CTR_JUMPS"]}
        if jumps:
            return False, "fault on the bus: authenticated frames lost (E2E counter jumps: " + \
                ", ".join(f"{who} {n}" for who, n in jumps.items()) + ")"
        return True, "completed"
