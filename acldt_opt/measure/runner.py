"""The loop measurement on the running bench: arm the injection, run, record, estimate (docs/measure.md).

:class:`MeasureClient` is the tuner with the measurement commit (MEAS_TONE…, MEAS_COMMIT, MEAS_AUTH
and both nodes' authenticated answers); its :class:`MeasureRecorder` gets every frame the tuner accepts
and keeps, per cycle, what the estimate needs — only from cycles an authenticator vouched for
(docs/security.md): FSW_TLM_MEAS e and r, FSW_TLM_1 limiter flags, FSW_TLM_6 latency (FSW_TLM_AUTH), ACT_CMD
u (ACT_AUTH), TRUTH_4/5 nozzle angle, rate and the command the plant applied (TRUTH_AUTH).
:func:`measure_session` runs any number of measurements in one bench (one pair of node processes,
one guest); :func:`measure` is ``acldt measure``: plan from the analytic loop, run, estimate, compare.
:func:`measure_in_process` is the same without the bus (:func:`simulated_record`: the in-process wire
loop with the injection, which gives a lockstep run's record to the last bit).
"""

from __future__ import annotations

import math
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from bus_defs import config as bus_config
from bus_defs import dbc
from bus_defs.cycle_auth import AuthCounters, CycleVerifier, authenticator_of, merged
from bus_defs.keyring import KeyRing
from bus_defs.measure_ctrl import answer_mac, measure_mac
from bus_defs.node_runtime import receive_filters
from bus_defs.rerun_stream import Serve
from flight_sw.config import FSW_BACKEND
from flight_sw.injection import SIGNALS
from flight_sw.params import ParamTable
from flight_sw.upload import BenchKeyError, default_key_path
from plant_sim.vehicle import Vehicle, load_vehicle, with_rk4_step

from ..analysis.cases import MARGINS, case_plant, fsw_table, get_case
from ..analysis.frequency import sample_plant_rk4
from ..analysis.margins import MarginEngine, Margins, load_bands
from ..bench.launcher import node_exited, processes
from ..bench.sil import node_commands, plant_flies, tap_command
from ..bench.tuner import START_TIMEOUT_S, SilError, SilResult, TunerClient
from ..errors import BenchError
from ..record.bus import run_recording
from .estimate import MeasuredPoint, chirp_points, delay_margins, fit_dwell, measured_margins
from .plan import MeasurePlan, plan_chirp, plan_dwell

Progress = Callable[[str], None]

#: the plant's integration step in a measurement: a quarter of the study's 5 ms. At 5 ms classical RK4
#: damps the second bending mode numerically (σ ≈ ω⁶h⁵/144 = 0.07 s⁻¹ against its structural 0.34 s⁻¹)
#: and the measured GMB is 1.4–1.7 dB below the exact model's; at 1.25 ms that damping is 4⁵ = 1024
#: times smaller, and what the measurement then shows is the flight software's (docs/measure.md).
#: ``None`` flies the vehicle file's step (the spec's 5 ms, the grid of every Max α).
MEASURE_RK4_STEP_S = 0.00125


#: frames a measurement's tuner does not need: its socket's kernel filter drops them (the guest's one CPU
#: is shared by the three processes; every frame the tuner decodes slows the loop). Every frame the
#: record is taken from is heard *with the rest of its authenticated group*: FSW_TLM_1…6 and FSW_TLM_MEAS
#: with FSW_TLM_AUTH, ACT_CMD with ACT_AUTH, TRUTH_1…9 with TRUTH_AUTH (the MAC covers all nine).
UNHEARD = ("SENSORS_IMU", "SENSORS_NOZ", "SENSORS_AUTH")
_WHO = {"MEAS_ACK": "flight software", "MEAS_PLANT_ACK": "plant"}


def measurement_filters() -> list[dict]:
    """The tuner socket's receive filters in a measurement: the DBC's frames but :data:`UNHEARD`."""
    return [f for f in receive_filters(None) if dbc.frame_name(f["can_id"]) not in UNHEARD]


class MeasureClient(TunerClient):
    """The tuner with the measurement commit (docs/measure.md, docs/security.md); every frame it
    accepts also goes to its :class:`MeasureRecorder` (decoded once), and the cycles of telemetry its
    FSW_TLM_AUTH check releases."""

    def __init__(self, bus: can.BusABC, **kwargs: Any) -> None:
        super().__init__(bus, **kwargs)
        self.recorder = MeasureRecorder(self.keys)
        #: the commits ``arm`` sent for the last plan (2: the first was refused NOT_AUTHENTICATED)
        self.commits = 0

    def _book(self, got: dbc.Received) -> None:
        super()._book(got)
        self.recorder.book(got)

    def _tlm_released(self, cycle: int, tlm: Mapping[str, Mapping[str, Any]]) -> None:
        super()._tlm_released(cycle, tlm)
        self.recorder.telemetry(cycle, tlm)

    def sim_ctrl(self, cmd: str, **kwargs: Any) -> int:
        fresh = super().sim_ctrl(cmd, **kwargs)
        if cmd == "START":  # the run's frames are authenticated with its START's freshness value
            self.recorder.start(fresh)
        return fresh

    def own_counters(self) -> dict[str, AuthCounters]:
        """The telemetry check's (``tuner``) and the recorder's (``recorder``: ACT_AUTH, TRUTH_AUTH)."""
        return {**super().own_counters(), "recorder": merged(*(v.counters for v in self.recorder.verifiers.values()))}

    def arm(self, plan: MeasurePlan, *, timeout: float = 10.0, attempts: int = 3) -> None:
        """Stage the plan's tones, commit them with a fresh authenticated MEAS_COMMIT + MEAS_AUTH and
        wait until the flight software and the plant both answer OK and armed — each answer taken only
        as its authenticator vouches for it as the answer to that MEAS_AUTH (MEAS_ACK_AUTH,
        MEAS_PLANT_ACK_AUTH: a forged answer decides nothing). A commit answered INCOMPLETE (a tone
        frame lost) is sent again, up to ``attempts`` times; one answered NOT_AUTHENTICATED (a staged
        tone overwritten by a MEAS_TONE without the key: docs/security.md) once, every tone staged
        again with a new freshness value."""
        retried = False
        for attempt in range(1, attempts + 1):
            self.commits = attempt
            answers = self._commit_measurement(plan, timeout)
            reasons = {n: dbc.enum_label(n, "MEAS_REASON", int(v["MEAS_REASON"])) for n, v in answers.items()}
            if all(r == "OK" and int(answers[n]["ARMED"]) == 1 for n, r in reasons.items()):
                return
            again = "INCOMPLETE" in reasons.values() or ("NOT_AUTHENTICATED" in reasons.values() and not retried)
            if not again or attempt == attempts:
                raise SilError("measurement refused: " + ", ".join(f"{_WHO[n]} {r}" for n, r in reasons.items())
                               + (" after one retry (the first commit was NOT_AUTHENTICATED: a staged tone "
                                  "overwritten; every tone was staged again)" if retried else ""))
            retried = retried or "NOT_AUTHENTICATED" in reasons.values()

    def _commit_measurement(self, plan: MeasurePlan, timeout: float) -> dict[str, dict]:
        inj = plan.injection()
        tones = [self.tx.message("MEAS_TONE", {"TONE_INDEX": i, "FREQ": t.omega, "AMPLITUDE": t.amplitude,
                                               "PHASE": t.phase}) for i, t in enumerate(inj.tones)]
        fresh = self.next_freshness()
        commit = self.tx.message("MEAS_COMMIT", {"MEAS_SIGNAL": SIGNALS.index(inj.signal), "TONE_COUNT": len(tones),
                                                 "RAMP": inj.ramp_cycles, "RUN_CYCLES": inj.run_cycles,
                                                 "FRESHNESS": fresh})
        for msg in (*tones, commit):
            self._transmit(msg)
        mac = measure_mac(self.key, fresh, bytes(commit.data), [bytes(m.data) for m in tones])
        self._send("MEAS_AUTH", {"AUTH_MAC": mac})
        found, refused = self._answers({n: (lambda p, a=str(authenticator_of(n)): answer_mac(self.key, a, mac, p))
                                        for n in _WHO}, timeout)
        if len(found) < len(_WHO):
            forged = f" ({refused} answers without the right authenticator refused)" if refused else ""
            raise SilError(f"no authenticated answer to the measurement commit from "
                           f"{', '.join(_WHO[n] for n in _WHO if n not in found)} within {timeout:g} s{forged}")
        return {n: dict(dbc.decode(n, p)) for n, p in found.items()}


@dataclass
class MeasureRecord:
    """Per-cycle samples of one measurement run: the cycles whose e, r (FSW_TLM_MEAS) and u (ACT_CMD)
    were all authenticated (FSW_TLM_AUTH with MEAS = 1, ACT_AUTH)."""

    k: np.ndarray
    e: np.ndarray
    r: np.ndarray
    u: np.ndarray
    limited: np.ndarray  # the FSW's magnitude or bucket limiter was active
    latency_us: np.ndarray  # FSW_TLM_6.LATENCY (0 in lockstep)
    applied: np.ndarray  # the command the plant applied over the cycle (TRUTH_5 of the next), NaN unknown
    max_delta: float = 0.0  # largest |δ| (TRUTH_4) and |δ̇| (TRUTH_5) of the run
    max_delta_rate: float = 0.0
    result: SilResult | None = None
    #: authenticated cycles with the injection in them (FSW_TLM_AUTH with MEAS = 1): the injection flew
    injected_cycles: int = 0
    #: what each check of the record saw (verified, auth_fail, conflicts, dropped, ctr_jumps, replayed),
    #: by authenticator; empty in process
    authentication: dict[str, dict[str, int]] = field(default_factory=dict)

    def to_json(self) -> dict:
        late = np.isfinite(self.applied) & (self.applied != self.u)
        return {"cycles_recorded": int(len(self.k)), "limited_cycles": int(np.sum(self.limited)),
                "late_commands": int(np.sum(late)), "max_delta_rad": self.max_delta,
                "max_delta_rate_rad_s": self.max_delta_rate, "injected_cycles": self.injected_cycles,
                "authentication": self.authentication}


class MeasureRecorder:
    """Keeps what a measurement's estimate needs, from authenticated cycles only (docs/security.md): the
    telemetry (e, r, limiter flags, latency) of the cycles the tuner's FSW_TLM_AUTH check releases
    (:meth:`telemetry`), the command of each cycle its ACT_AUTH vouches for, and the plant's truth
    (applied command, δ, δ̇) of each cycle its TRUTH_AUTH vouches for; a frame is a candidate until then,
    and a forged one never enters the record (the verifiers count it: the run is then invalid)."""

    def __init__(self, key: bytes | KeyRing) -> None:
        self.verifiers = {a: CycleVerifier(key, a) for a in ("ACT_AUTH", "TRUTH_AUTH")}
        self.reset()

    def reset(self) -> None:
        self._cols: dict[str, dict[int, float]] = {n: {} for n in ("e", "r", "u", "lim", "lat", "applied")}
        self.max_delta = self.max_delta_rate = 0.0
        self.injected = 0

    def start(self, run_freshness: int) -> None:
        """A run's START: nothing recorded, the checks bound to the run's freshness value."""
        self.reset()
        for v in self.verifiers.values():
            v.start(run_freshness)

    def book(self, got: dbc.Received) -> None:
        """A frame the tuner accepted: a candidate of its cycle, or an authenticator that releases one."""
        v, name = got.values, got.name
        assert v is not None and name is not None
        if name in self.verifiers:
            verifier = self.verifiers[name]
            released = verifier.auth(int(v[verifier.signer.cycle_signal]), int(v["AUTH_MAC"]))
            if released is not None:
                self._released(int(v[verifier.signer.cycle_signal]), released)
            return
        verifier = self.verifiers.get(authenticator_of(name) or "")
        if verifier is not None:
            verifier.offer(name, v, got.payload)

    def _released(self, k: int, frames: Mapping[str, bytes]) -> None:
        c = self._cols
        if "ACT_CMD" in frames:
            c["u"][k] = float(dbc.decode("ACT_CMD", frames["ACT_CMD"])["DELTA_C"])
            return
        delta, rates = dbc.decode("TRUTH_4", frames["TRUTH_4"]), dbc.decode("TRUTH_5", frames["TRUTH_5"])
        self.max_delta = max(self.max_delta, abs(float(delta["DELTA"])))
        self.max_delta_rate = max(self.max_delta_rate, abs(float(rates["DELTA_DOT"])))
        if k > 0:
            c["applied"][k - 1] = float(rates["DELTA_C_APPLIED"])

    def telemetry(self, k: int, tlm: Mapping[str, Mapping[str, Any]]) -> None:
        """The telemetry of cycle ``k`` that FSW_TLM_AUTH vouched for (frame name → signals)."""
        c = self._cols
        c["lim"][k] = float(int(tlm["FSW_TLM_1"]["MAG_LIM"]) or int(tlm["FSW_TLM_1"]["BUCKET_LIM"]))
        c["lat"][k] = float(tlm["FSW_TLM_6"]["LATENCY"])
        if "FSW_TLM_MEAS" in tlm:
            c["e"][k], c["r"][k] = float(tlm["FSW_TLM_MEAS"]["INJ"]), float(tlm["FSW_TLM_MEAS"]["LOOP_RETURN"])
            self.injected += 1

    def record(self, result: SilResult | None = None, telemetry: AuthCounters | None = None) -> MeasureRecord:
        """The record so far; ``telemetry``: the FSW_TLM_AUTH check's counters (the tuner's)."""
        c = self._cols
        ks = np.array(sorted(set(c["e"]) & set(c["r"]) & set(c["u"])), dtype=int)

        def col(name: str, default: float) -> np.ndarray:
            return np.array([c[name].get(int(k), default) for k in ks], dtype=float)

        checks = {**({"FSW_TLM_AUTH": telemetry} if telemetry is not None else {}), **{
            a: v.counters for a, v in self.verifiers.items()}}
        return MeasureRecord(k=ks, e=col("e", 0.0), r=col("r", 0.0), u=col("u", 0.0),
                             limited=col("lim", 0.0) > 0, latency_us=col("lat", 0.0),
                             applied=col("applied", math.nan), max_delta=self.max_delta,
                             max_delta_rate=self.max_delta_rate, result=result, injected_cycles=self.injected,
                             authentication={a: n.as_dict() for a, n in checks.items()})


@dataclass(frozen=True)
class MeasureRun:
    """Where and how to run measurements (the bench's settings; what to measure is a :class:`MeasureJob`)."""

    bus: bus_config.BusConfig
    mode: str = "lockstep"
    noise: bool = False
    seed: int = 1
    backend: str = FSW_BACKEND
    vehicle_path: str | None = None
    rk4_step_s: float | None = MEASURE_RK4_STEP_S  # the plant's integration step; None: the vehicle file's
    fsw_debug: tuple[str, ...] = ()
    node_output: bool = True
    lockstep_timeout: float = 5.0
    progress_timeout: float = 20.0
    start_timeout: float = START_TIMEOUT_S
    key_file: Path | None = None
    state_file: Path | None = None
    #: a recording of every frame (docs/rerun.md): a file or a live viewer here, or (``forward``) a tap's
    #: file that the host's recorder follows
    rrd: Path | None = None
    spawn: bool = False
    connect: str | None = None
    serve: Serve | None = None
    forward: Path | None = None

    def vehicle(self) -> Vehicle:
        """The vehicle the bench flies: the file's (or the package's), with :attr:`rk4_step_s` if set."""
        return measured_vehicle(self.vehicle_path, self.rk4_step_s)


def attacked(result: SilResult) -> bool:
    """Whether any receiver of the run (a node, the tuner, the measurement's recorder) saw a conflicting
    frame or a failed authenticator: frames without the key (docs/security.md)."""
    return any(c and (c["AUTH_FAIL"] or c["CONFLICTS"]) for c in result.bus_security.values())


def measured_vehicle(vehicle_path: str | None = None, rk4_step_s: float | None = None) -> Vehicle:
    """The vehicle of a measurement: ``vehicle_path``'s (default: the package's), integrated with
    ``rk4_step_s`` when given (the plant process gets the same float: ``--rk4-step``)."""
    vehicle = load_vehicle(vehicle_path) if vehicle_path else load_vehicle()
    return with_rk4_step(vehicle, rk4_step_s, "--rk4-step-ms") if rk4_step_s is not None else vehicle


@dataclass(frozen=True)
class MeasureJob:
    """One measurement: the case and point (for the plant's RESET), the table and the plan."""

    case: int
    point: str
    table: ParamTable
    plan: MeasurePlan


def measure_session(run: MeasureRun, jobs: Sequence[MeasureJob],
                    progress: Progress | None = None) -> list[MeasureRecord]:
    """Every job in one bench: start the nodes, then per job upload, RESET, arm, START … SIM_RESULT.
    Runs where the bus is (the CLI re-executes itself there). Raises :class:`SilError`/:class:`BenchError`."""
    say = progress or (lambda _: None)
    vehicle = run.vehicle()
    key_file = run.key_file or default_key_path()
    try:
        key = KeyRing(key_file)  # its newest key; a rotation is taken at the next RESET
    except BenchKeyError as exc:
        raise BenchError(str(exc)) from None
    pm = case_plant(get_case(jobs[0].case), vehicle)
    others = {j.case for j in jobs if case_plant(get_case(j.case), vehicle).condition.name != pm.condition.name}
    if others:  # the plant process flies one flight condition
        raise ValueError(f"one bench flies one flight condition: case(s) {sorted(others)} need another "
                         f"than case {jobs[0].case}'s {pm.condition.name}")
    commands = node_commands(run.bus, vehicle, pm, vehicle_path=run.vehicle_path, rk4_step_s=run.rk4_step_s,
                             lockstep_timeout=run.lockstep_timeout,
                             backend=run.backend, fsw_debug=run.fsw_debug, key_file=key_file,
                             state_file=run.state_file, stdout=None if run.node_output else subprocess.DEVNULL)
    if run.forward is not None:  # the host records: a tap forwards every frame (REC-14), the tuner stays lean
        commands.insert(0, tap_command(run.bus.channel, run.forward))
    recording = run_recording(f"measure_case{jobs[0].case}_{jobs[0].point}", run.mode, rrd=run.rrd, spawn=run.spawn,
                              connect=run.connect, serve=run.serve)
    bus = bus_config.open_bus(run.bus)
    bus.set_filters(measurement_filters() if recording is None else receive_filters(None))  # a recording: all
    records = []
    try:
        say(f"starting the plant and the flight software ({run.backend} law) on {run.bus.channel}")
        with processes(commands) as procs:
            client = MeasureClient(bus, key=key, listeners=[recording.listener] if recording is not None else [])
            client.vehicle_crc = plant_flies(vehicle, pm, run.rk4_step_s)  # a result naming another is refused
            recorder = client.recorder  # started at each START (MeasureClient.sim_ctrl)
            client.wait_nodes(timeout=run.start_timeout, exited=node_exited(procs), say=say)
            for job in jobs:
                crc = client.upload(job.table)
                client.reset(case=job.case, point=job.point, mode=run.mode, noise=run.noise, seed=run.seed)
                client.arm(job.plan)
                say(f"case {job.case} {job.point}: {len(job.plan.tones)} tone(s), {job.plan.run_cycles} cycles "
                    f"({run.mode})")
                result = client.run(mode=run.mode, table_crc=crc, progress_timeout=run.progress_timeout,
                                    total_timeout=max(600.0, 0.2 * job.plan.run_cycles), progress=say)
                client.sim_ctrl("STOP", mode=run.mode)
                records.append(recorder.record(result, client.tlm_auth.counters))
                if not result.valid and run.mode == "lockstep" and not attacked(result):
                    # real time, or an attack (the record has only authenticated cycles): reported, invalid
                    raise SilError(f"case {job.case} {job.point}: the measurement run failed: {result.reason}")
    finally:
        bus.shutdown()
        if recording is not None:
            say(f"recorded {recording.finish()['frames']} frames")
    return records


# ---------------------------------------------------------------------------------- the estimate

#: the stated tolerance of a measured margin against its analytic value (docs/measure.md, MEAS-5)
TOLERANCE = {"gain_db": 0.2, "phase_deg": 1.0}


def _tolerance(name: str) -> float:
    return TOLERANCE["phase_deg"] if name in ("pmr", "pmb") else TOLERANCE["gain_db"]


def _difference(a: dict, b: dict) -> dict:
    return {m: None if a.get(m) is None or b.get(m) is None else a[m] - b[m] for m in MARGINS}


def _crossings_json(m: Margins) -> dict:
    return {n: [{"rad_s": c.omega, "gain_db": c.gain_db, "phase_deg": c.phase_deg} for c in cs]
            for n, cs in m.crossings.items()}


@dataclass
class MeasureResult:
    """One measurement: the measured points and margins beside the analytic ones."""

    case: int
    point: str
    backend: str
    mode: str
    plan: MeasurePlan
    record: MeasureRecord
    points: list[MeasuredPoint]
    measured: Margins
    analytic: Margins  # the margin engine's (= acldt evaluate --backend B)
    bench_model: Margins  # the same engine on the plant as the bench integrates it (RK4)
    computation_delay_s: float = 0.0
    rk4_step_s: float = 0.0  # the plant's integration step in the measured runs
    warnings: list[str] = field(default_factory=list)
    # at the points
    bench_model_loop: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=complex), repr=False)

    @property
    def valid(self) -> bool:
        """The run's verdict (:class:`~acldt_opt.bench.tuner.SilResult`): False for an attack on the bus
        (the record then holds only authenticated cycles, and the result says so), a real-time run
        with too many late commands, or one that did not complete. In process: True."""
        return self.record.result is None or self.record.result.valid

    @property
    def reason(self) -> str:
        return "in process" if self.record.result is None else self.record.result.reason

    def delay(self) -> dict:
        """The delay figures: the bench's effective delay from the measured phase (against the bench
        model), and per 0 dB crossover — measured (``crossovers``) and the model's (``model_crossovers``,
        there even when a broken real-time run measured none) — the delay margin and, in real time, the
        phase the measured sensor-to-command latency costs and the delay margin that remains."""
        use = [i for i, p in enumerate(self.points) if not p.role.startswith("gmb")]  # not the resonance
        out: dict[str, Any] = {"effective_delay_ms": None, "crossovers": delay_margins(self.measured),
                               "model_crossovers": delay_margins(self.analytic)}
        if use and len(self.bench_model_loop) == len(self.points):
            w = np.array([self.points[i].omega for i in use])
            dphi = np.angle(np.array([self.points[i].L for i in use]) / self.bench_model_loop[use])
            out["effective_delay_ms"] = float(-1e3 * np.sum(w * dphi) / np.sum(w * w))  # ∠ = −ωτ, least squares
        lat = self.record.latency_us * 1e-6  # the bench's timing: every recorded cycle of the run
        if self.mode == "realtime" and len(lat):
            q = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "max": float(np.max(lat))}
            out["latency_ms"] = {k: 1e3 * v for k, v in q.items()}
            extra = q["p99"] - self.computation_delay_s  # beyond what the model (and the plant) assumes
            for c in out["crossovers"] + out["model_crossovers"]:
                c["latency_phase_deg"] = {k: math.degrees(c["rad_s"] * v) for k, v in q.items()}
                c["remaining_delay_margin_ms"] = c["delay_margin_ms"] - 1e3 * extra
        return out

    def to_json(self) -> dict:
        m, a, b = self.measured.as_dict(), self.analytic.as_dict(), self.bench_model.as_dict()
        diff = _difference(m, a)
        return {
            "case": self.case, "point": self.point, "backend": self.backend, "mode": self.mode,
            "valid": self.valid, "reason": self.reason,
            "bus_security": {} if self.record.result is None else self.record.result.bus_security,
            "signal": self.plan.signal.lower(), "plant_rk4_step_s": self.rk4_step_s, "margins": m, "analytic": a,
            "difference": diff,
            "bench_model": b, "difference_bench_model": _difference(m, b),
            "tolerance": dict(TOLERANCE),
            "within_tolerance": {k: None if v is None else abs(v) <= _tolerance(k) for k, v in diff.items()},
            "within_tolerance_bench_model": {k: None if v is None else abs(v) <= _tolerance(k)
                                             for k, v in _difference(m, b).items()},
            "pmb_gain_stabilised": self.measured.pmb_gain_stabilised,
            "crossings": _crossings_json(self.measured), "analytic_crossings": _crossings_json(self.analytic),
            "residual": {"max_sigma_db": max((p.sigma_db for p in self.points), default=None),
                         "max_sigma_deg": max((p.sigma_deg for p in self.points), default=None)},
            "points": [p.to_json() for p in self.points], "plan": self.plan.to_json(),
            "record": self.record.to_json(), "delay": self.delay(), "warnings": list(self.warnings),
        }


def _checks(record: MeasureRecord, plan: MeasurePlan, pm: Any) -> list[str]:
    """What makes a record nonlinear or incomplete, in words."""
    out = []
    if record.result is not None and not record.result.valid:
        out.append(f"the run is invalid ({record.result.reason}, {record.result.cycles} cycles): "
                   "the estimate uses what was recorded (authenticated cycles only)")
    if record.injected_cycles < plan.run_cycles:
        out.append(f"the injection flew in {record.injected_cycles} of the run's {plan.run_cycles} cycles "
                   "(authenticated FSW_TLM_MEAS)")
    window = record.k >= plan.settle_cycles
    expected = plan.run_cycles - plan.settle_cycles
    if int(np.sum(window)) < 0.95 * expected:
        out.append(f"only {int(np.sum(window))} of the window's {expected} cycles were recorded")
    if np.any(record.limited):
        out.append(f"a flight-software limiter was active in {int(np.sum(record.limited))} cycles: "
                   "the loop was not linear there")
    if record.max_delta_rate >= 0.95 * pm.act_rate or record.max_delta >= 0.95 * pm.act_lim:
        out.append(f"the nozzle came within 5 % of its rate or position limit (|rate| {record.max_delta_rate:.3f} "
                   f"rad/s, |delta| {record.max_delta:.4f} rad)")
    late = np.isfinite(record.applied) & (record.applied != record.u)
    if np.any(late[window]):
        n_late = int(np.sum(late[window]))
        out.append(f"{n_late} commands of the window missed the plant's deadline (held one cycle)"
                   + ("; the host did not hold real time: this is not the designed loop"
                      if n_late > 0.2 * expected else ""))
    top = float(dbc.signal("FSW_TLM_6", "LATENCY").maximum)
    if len(record.latency_us) and np.max(record.latency_us) >= top:
        out.append(f"the latency reached its field's limit ({top / 1e3:.3f} ms): the real one was larger")
    return out


def estimate(job: MeasureJob, record: MeasureRecord, engine: MarginEngine, bench_engine: MarginEngine,
             mode: str) -> MeasureResult:
    """The measured points and margins of one record, beside the analytic ones."""
    plan = job.plan
    window = record.k >= plan.settle_cycles
    if plan.signal == "DWELL":
        points = fit_dwell(record.k[window], record.r[window], record.u[window], [t.omega for t in plan.tones],
                           plan.T, [t.role for t in plan.tones])
    else:
        lo, hi = plan.tones[0].omega, plan.tones[1].omega
        points = chirp_points(record.e[window], record.r[window], record.u[window], plan.T, lo=lo, hi=hi,
                              min_coherence=0.5)
    res = MeasureResult(case=job.case, point=job.point, backend=engine.backend, mode=mode, plan=plan, record=record,
                        points=points, measured=measured_margins(points, engine.bands),
                        analytic=engine.margins(job.table), bench_model=bench_engine.margins(job.table),
                        computation_delay_s=engine.sp.delay, rk4_step_s=engine.pm.vehicle.timing.rk4_step_s,
                        warnings=_checks(record, plan, engine.pm),
                        bench_model_loop=bench_engine.loop(job.table, np.array([p.omega for p in points])))
    return res


def engines(case: int, vehicle: Any, backend: str) -> tuple[MarginEngine, MarginEngine]:
    """The analytic margin engine of ``backend`` (acldt evaluate's) and the same on the bench's
    integrator (:func:`acldt_opt.analysis.frequency.sample_plant_rk4`)."""
    pm = case_plant(get_case(case), vehicle)
    bands = load_bands(case)
    return (MarginEngine(pm, bands, backend=backend),
            MarginEngine(pm, bands, backend=backend, sp=sample_plant_rk4(pm)))


def plan_of(engine: MarginEngine, table: ParamTable, signal: str, **kw: Any) -> MeasurePlan:
    return plan_dwell(engine, table, **kw) if signal == "dwell" else plan_chirp(engine, table, **kw)


def measure(run: MeasureRun, points: Sequence[tuple[int, str, dict]], *, signal: str = "dwell",
            plan_options: dict | None = None, progress: Progress | None = None) -> list[MeasureResult]:
    """Measure each (case, point, design) on one bench and estimate (``acldt measure``, the tests)."""
    vehicle = run.vehicle()
    jobs, engs = [], []
    for case, point, design in points:
        eng, bench = engines(case, vehicle, run.backend)
        table = fsw_table(get_case(case), design, eng.pm)
        jobs.append(MeasureJob(case, point, table, plan_of(eng, table, signal, **(plan_options or {}))))
        engs.append((eng, bench))
    records: list[MeasureRecord] = []
    start = 0
    for i in range(1, len(jobs) + 1):  # one bench per run of consecutive jobs on one flight condition
        if i == len(jobs) or engs[i][0].pm.condition.name != engs[start][0].pm.condition.name:
            records += measure_session(run, jobs[start:i], progress)
            start = i
    return [estimate(j, r, e, b, run.mode) for j, r, (e, b) in zip(jobs, records, engs, strict=True)]


def simulated_record(job: MeasureJob, pm: Any, *, backend: str, noise: bool = False, seed: int = 1) -> MeasureRecord:
    """The record a lockstep measurement run gives, from the in-process wire loop
    (:func:`acldt_opt.analysis.transient.simulate` with the injection): the same plant cycle, law,
    injection and wire formats as the bench, without the bus (docs/measure.md: the ten-point test)."""
    from plant_sim.wind import RampWind

    from ..analysis.transient import TransientConfig, simulate

    n = job.plan.run_cycles
    half = n * job.plan.T / 2.0
    cfg = TransientConfig(noise=noise, seed=seed, wire=True, backend=backend, injection=job.plan.injection(),
                          wind=RampWind(peak_deg=0.0, rise_s=half, fall_s=half))
    h = simulate(pm, job.table, cfg, record=True).history
    k = np.arange(len(h["delta_c"]))
    return MeasureRecord(k=k, e=h["injected"][:, 0], r=h["law_delta_c"][:, 0], u=h["delta_c"][:, 0],
                         limited=np.zeros(len(k), dtype=bool), latency_us=np.zeros(len(k)), applied=h["delta_c"][:, 0],
                         max_delta=float(np.max(np.abs(h["delta"]))), injected_cycles=len(k))


def measure_in_process(points: Sequence[tuple[int, str, dict]], *, backend: str, signal: str = "dwell",
                       plan_options: dict | None = None, vehicle_path: str | None = None,
                       rk4_step_s: float | None = MEASURE_RK4_STEP_S) -> list[MeasureResult]:
    """:func:`measure` with :func:`simulated_record` for the bench: the lockstep measurement without the bus."""
    vehicle = measured_vehicle(vehicle_path, rk4_step_s)
    out = []
    for case, point, design in points:
        eng, bench = engines(case, vehicle, backend)
        table = fsw_table(get_case(case), design, eng.pm)
        job = MeasureJob(case, point, table, plan_of(eng, table, signal, **(plan_options or {})))
        out.append(estimate(job, simulated_record(job, eng.pm, backend=backend), eng, bench, "lockstep"))
    return out
