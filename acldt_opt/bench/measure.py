"""The loop measurement on the running bench: arm the injection, run, record, estimate (docs/measure.md).

:class:`MeasureClient` is the tuner with the measurement commit (MEAS_TONE…, MEAS_COMMIT, MEAS_AUTH
and both nodes' answers); :class:`MeasureRecorder` hears every frame of a run and keeps, per cycle,
what the estimate needs (FSW_TLM_MEAS e and r, ACT_CMD u, FSW_TLM_1 limiter flags and latency,
TRUTH_4/5 nozzle angle, rate and the command the plant applied). :func:`measure_session` runs any
number of measurements in one bench (one pair of node processes, one guest); :func:`measure` is
``acldt measure``: plan from the analytic loop, run, estimate, compare.
"""

from __future__ import annotations

import math
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from bus_defs import config as bus_config
from bus_defs import dbc
from bus_defs.measure_ctrl import measure_mac
from bus_defs.node_runtime import receive_filters
from flight_sw.config import FSW_BACKEND
from flight_sw.injection import SIGNALS
from flight_sw.params import ParamTable
from flight_sw.upload import BenchKeyError, default_key_path, load_key
from plant_sim.vehicle import load_vehicle

from ..analysis.cases import case_plant, fsw_table, get_case
from ..analysis.frequency import sample_plant_rk4
from ..analysis.loop_measure import MeasuredPoint, chirp_points, delay_margins, fit_dwell, measured_margins
from ..analysis.margins import MarginEngine, Margins, load_bands
from ..analysis.measure_plan import MeasurePlan, plan_chirp, plan_dwell
from ..analysis.cases import MARGINS
from ..errors import BenchError
from .launcher import processes
from .sil import node_commands
from .tuner import SilError, SilResult, TunerClient

Progress = Callable[[str], None]
_REASON_OK = dbc.enum_value("MEAS_ACK", "MEAS_REASON", "OK")
_TAG_MOD = dbc.counter_modulus("FSW_TLM_MEAS", "CYCLE_TAG")
_CYCLE_MOD = dbc.counter_modulus("FSW_TLM_1", "CYCLE")


#: frames a measurement's tuner does not need: its socket's kernel filter drops them (the guest's one CPU
#: is shared by the three processes; every frame the tuner decodes slows the loop)
UNHEARD = ("SENSORS_IMU", "SENSORS_NOZ", "FSW_TLM_2", "FSW_TLM_3", "FSW_TLM_5", "TRUTH_2", "TRUTH_3", "TRUTH_6",
           "TRUTH_7", "TRUTH_8", "TRUTH_9")


def measurement_filters() -> list[dict]:
    """The tuner socket's receive filters in a measurement: the DBC's frames but :data:`UNHEARD`."""
    return [f for f in receive_filters(None) if dbc.frame_name(f["can_id"]) not in UNHEARD]


class MeasureClient(TunerClient):
    """The tuner with the measurement commit (docs/measure.md, docs/security.md); every frame it
    accepts also goes to its :class:`MeasureRecorder` (decoded once)."""

    def __init__(self, bus: can.BusABC, **kwargs: Any) -> None:
        super().__init__(bus, **kwargs)
        self.recorder = MeasureRecorder()

    def _book(self, got: dbc.Received) -> None:
        super()._book(got)
        self.recorder.book(got)

    def arm(self, plan: MeasurePlan, *, timeout: float = 10.0, attempts: int = 3) -> None:
        """Stage the plan's tones, commit them with a fresh authenticated MEAS_COMMIT + MEAS_AUTH and
        wait until the flight software and the plant both answer OK and armed (a commit answered
        INCOMPLETE — a tone frame lost — is sent again, up to ``attempts`` times)."""
        for attempt in range(1, attempts + 1):
            answers = self._commit_measurement(plan, timeout)
            reasons = {n: dbc.enum_label(n, "MEAS_REASON", int(v["MEAS_REASON"])) for n, v in answers.items()}
            if all(r == "OK" and int(answers[n]["ARMED"]) == 1 for n, r in reasons.items()):
                return
            if "INCOMPLETE" not in reasons.values() or attempt == attempts:
                who = {"MEAS_ACK": "flight software", "MEAS_PLANT_ACK": "plant"}
                raise SilError("measurement refused: " + ", ".join(f"{who[n]} {r}" for n, r in reasons.items()))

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
        answers: dict[str, dict] = {}
        deadline = self.clock() + timeout
        while len(answers) < 2:
            got = self._pump(deadline, lambda g: g.name in ("MEAS_ACK", "MEAS_PLANT_ACK"))
            if got is None:
                missing = {"MEAS_ACK": "flight software", "MEAS_PLANT_ACK": "plant"}.keys() - answers.keys()
                raise SilError(f"no answer to the measurement commit from {', '.join(sorted(missing))} "
                               f"within {timeout:g} s")
            answers[str(got.name)] = dict(got.values or {})
        return answers


@dataclass
class MeasureRecord:
    """Per-cycle samples of one measurement run (cycles with e, r and u all received)."""

    k: np.ndarray
    e: np.ndarray
    r: np.ndarray
    u: np.ndarray
    limited: np.ndarray  # the FSW's magnitude or bucket limiter was active
    latency_us: np.ndarray  # FSW_TLM_1.LATENCY (0 in lockstep)
    applied: np.ndarray  # the command the plant applied over the cycle (TRUTH_5 of the next), NaN unknown
    max_delta: float = 0.0  # largest |δ| (TRUTH_4) and |δ̇| (TRUTH_5) of the run
    max_delta_rate: float = 0.0
    result: SilResult | None = None

    def to_json(self) -> dict:
        late = np.isfinite(self.applied) & (self.applied != self.u)
        return {"cycles_recorded": int(len(self.k)), "limited_cycles": int(np.sum(self.limited)),
                "late_commands": int(np.sum(late)), "max_delta_rad": self.max_delta,
                "max_delta_rate_rad_s": self.max_delta_rate}


class MeasureRecorder:
    """Keeps, from the frames the tuner accepted, what a measurement's estimate needs."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._tlm_k: int | None = None
        self._truth_k: int | None = None
        self._cols: dict[str, dict[int, float]] = {n: {} for n in ("e", "r", "u", "lim", "lat", "applied")}
        self.max_delta = self.max_delta_rate = 0.0

    def book(self, got: dbc.Received) -> None:
        v, c = got.values, self._cols
        assert v is not None
        if got.name == "FSW_TLM_1":
            self._tlm_k = int(v["CYCLE"])
            c["lim"][self._tlm_k] = float(int(v["MAG_LIM"]) or int(v["BUCKET_LIM"]))
            c["lat"][self._tlm_k] = float(v["LATENCY"])
        elif got.name == "FSW_TLM_MEAS" and self._tlm_k is not None:
            k = self._tlm_k - ((self._tlm_k - int(v["CYCLE_TAG"])) % _TAG_MOD)
            c["e"][k], c["r"][k] = float(v["INJ"]), float(v["LOOP_RETURN"])
        elif got.name == "ACT_CMD":
            c["u"].setdefault(int(v["CYCLE_ECHO"]), float(v["DELTA_C"]))  # the first: not a held re-send
        elif got.name == "TRUTH_1":
            self._truth_k = int(v["CYCLE"])
        elif got.name == "TRUTH_4":
            self.max_delta = max(self.max_delta, abs(float(v["DELTA"])))
        elif got.name == "TRUTH_5" and self._truth_k is not None:
            self.max_delta_rate = max(self.max_delta_rate, abs(float(v["DELTA_DOT"])))
            if self._truth_k > 0:
                c["applied"][self._truth_k - 1] = float(v["DELTA_C_APPLIED"])

    def record(self, result: SilResult | None = None) -> MeasureRecord:
        c = self._cols
        ks = np.array(sorted(set(c["e"]) & set(c["r"]) & set(c["u"])), dtype=int)

        def col(name: str, default: float) -> np.ndarray:
            return np.array([c[name].get(int(k), default) for k in ks], dtype=float)

        return MeasureRecord(k=ks, e=col("e", 0.0), r=col("r", 0.0), u=col("u", 0.0),
                             limited=col("lim", 0.0) > 0, latency_us=col("lat", 0.0),
                             applied=col("applied", math.nan), max_delta=self.max_delta,
                             max_delta_rate=self.max_delta_rate, result=result)


@dataclass(frozen=True)
class MeasureRun:
    """Where and how to run measurements (the bench's settings; what to measure is a :class:`MeasureJob`)."""

    bus: bus_config.BusConfig
    mode: str = "lockstep"
    noise: bool = False
    seed: int = 1
    backend: str = FSW_BACKEND
    vehicle_path: str | None = None
    fsw_debug: tuple[str, ...] = ()
    node_output: bool = True
    lockstep_timeout: float = 5.0
    progress_timeout: float = 20.0
    start_timeout: float = 60.0
    key_file: Path | None = None
    state_file: Path | None = None


@dataclass(frozen=True)
class MeasureJob:
    """One measurement: the case and point (for the plant's RESET), the table and the plan."""

    case: int
    point: str
    table: ParamTable
    plan: MeasurePlan


def measure_session(run: MeasureRun, jobs: Sequence[MeasureJob], progress: Progress | None = None) -> list[MeasureRecord]:
    """Every job in one bench: start the nodes, then per job upload, RESET, arm, START … SIM_RESULT.
    Runs where the bus is (the CLI re-executes itself there). Raises :class:`SilError`/:class:`BenchError`."""
    say = progress or (lambda _: None)
    vehicle = load_vehicle(run.vehicle_path) if run.vehicle_path else load_vehicle()
    key_file = run.key_file or default_key_path()
    try:
        key = load_key(key_file)
    except BenchKeyError as exc:
        raise BenchError(str(exc)) from None
    pm = case_plant(get_case(jobs[0].case), vehicle)
    commands = node_commands(run.bus, vehicle, pm, vehicle_path=run.vehicle_path, lockstep_timeout=run.lockstep_timeout,
                             backend=run.backend, fsw_debug=run.fsw_debug, key_file=key_file,
                             state_file=run.state_file, stdout=None if run.node_output else subprocess.DEVNULL)
    bus = bus_config.open_bus(run.bus)
    bus.set_filters(measurement_filters())
    records = []
    try:
        say(f"starting the plant and the flight software ({run.backend} law) on {run.bus.channel}")
        with processes(commands):
            client = MeasureClient(bus, key=key)
            recorder = client.recorder
            client.wait_nodes(timeout=run.start_timeout)
            for job in jobs:
                crc = client.upload(job.table)
                client.reset(case=job.case, point=job.point, mode=run.mode, noise=run.noise, seed=run.seed)
                client.arm(job.plan)
                say(f"case {job.case} {job.point}: {len(job.plan.tones)} tone(s), {job.plan.run_cycles} cycles "
                    f"({run.mode})")
                recorder.reset()
                result = client.run(mode=run.mode, table_crc=crc, progress_timeout=run.progress_timeout,
                                    total_timeout=max(600.0, 0.2 * job.plan.run_cycles), progress=say)
                client.sim_ctrl("STOP", mode=run.mode)
                records.append(recorder.record(result))
                if not result.valid:
                    raise SilError(f"case {job.case} {job.point}: the measurement run failed: {result.reason}")
    finally:
        bus.shutdown()
    return records
