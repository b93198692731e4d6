"""What the plant's frames carry, pure (no bus): the run record a RESET loads and the signals of
STATUS_PLANT, TRUTH_1..9, SENSORS_IMU/NOZ, MEAS_PLANT_ACK and SIM_RESULT. The node
(:mod:`plant_sim.node`) sends them; requirements: docs/plant_process.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

from bus_defs import dbc
from bus_defs.measure_ctrl import MeasureRequest

from .run import Truth

__all__ = ["CYCLE_MOD", "NOMINAL", "RunRecord", "cycle_frames", "meas_plant_ack", "result_signals",
           "report_signals", "result_frames", "run_record_of_sim_ctrl", "status_plant_signals", "truth_frames"]

NOMINAL: Final = dbc.enum_value("SIM_CTRL", "CONDITION", "NOMINAL")
CYCLE_MOD: Final = dbc.counter_modulus("SENSORS_IMU", "CYCLE")
_TAG_MOD: Final = dbc.counter_modulus("TRUTH_2", "CYCLE_TAG")


@dataclass
class RunRecord:
    """What the plant knows about the current/last run (also for tests driving the node)."""

    case: int = 0
    point: int = 0
    condition: int = NOMINAL
    noise: int = 1
    seed: int = 1
    sim_mode: int = 0
    cycles: int = 0
    max_alpha_rad: float = 0.0
    valid: bool = False
    late_commands: int = 0
    overruns: int = 0
    lateness_s: list[float] = field(default_factory=list)

    def note_lateness(self, late_s: float, T: float) -> None:
        """Real time: cycle started ``late_s`` after its due time (an overrun past one period)."""
        self.lateness_s.append(late_s)
        if late_s > T:
            self.overruns += 1


def run_record_of_sim_ctrl(v: dict) -> RunRecord:
    """A RESET's SIM_CTRL signals: what the plant is to fly and echo."""
    return RunRecord(case=int(v["CASE_NUM"]), point=int(v["POINT"]), condition=int(v["CONDITION"]),
                     noise=int(v["NOISE"]), seed=int(v["SEED"]), sim_mode=int(v["SIM_MODE"]))


def status_plant_signals(state: int, info: RunRecord, cycle: int) -> dict:
    """STATUS_PLANT: the state, the loaded run (echo of the RESET) and the cycle."""
    return {"PLANT_STATE": state, "SIM_MODE": info.sim_mode, "NOISE": info.noise, "POINT": info.point,
            "CASE_NUM": info.case, "CONDITION": info.condition, "CYCLE": cycle % CYCLE_MOD,
            "OVERRUNS": min(info.overruns, 255), "LATE_CMDS": min(info.late_commands, 255)}


def truth_frames(k: int, T: float, tr: Truth) -> list[tuple[str, dict]]:
    """TRUTH_1..9 of state k (batch member 0)."""
    tag = k % _TAG_MOD
    q = [float(v) for v in tr.q[0]]
    return [
        ("TRUTH_1", {"CYCLE": k % CYCLE_MOD, "SIM_TIME": round(k * T * 1e6) / 1e6}),
        ("TRUTH_2", {"CYCLE_TAG": tag, "ALPHA": float(tr.alpha[0]), "ALPHA_W": tr.alpha_w}),
        ("TRUTH_3", {"CYCLE_TAG": tag, "THETA": float(tr.theta[0]), "THETA_DOT": float(tr.theta_dot[0])}),
        ("TRUTH_4", {"CYCLE_TAG": tag, "GAMMA": float(tr.gamma[0]), "DELTA": float(tr.delta[0])}),
        ("TRUTH_5", {"CYCLE_TAG": tag, "DELTA_DOT": float(tr.delta_dot[0]),
                     "DELTA_C_APPLIED": float(tr.delta_c_applied[0])}),
        ("TRUTH_6", {"CYCLE_TAG": tag, "Q1": q[0], "Q2": q[1]}),
        ("TRUTH_7", {"CYCLE_TAG": tag, "Q3": q[2], "Q4": q[3]}),
        ("TRUTH_8", {"CYCLE_TAG": tag, "Q5": q[4], "Q6": q[5]}),
        ("TRUTH_9", {"CYCLE_TAG": tag, "Q7": q[6]}),
    ]


def cycle_frames(k: int, T: float, tr: Truth, sample: tuple) -> list[tuple[str, dict]]:
    """Cycle k's frames in sending order: TRUTH_1..9 (state k), then SENSORS_IMU and SENSORS_NOZ of
    the IMU ``sample`` (θm, Δv, δm; batch member 0)."""
    th_m, dv, d_m = sample
    return [*truth_frames(k, T, tr),
            ("SENSORS_IMU", {"CYCLE": k % CYCLE_MOD, "THETA_M": float(th_m[0]), "DV_N": float(dv[0])}),
            ("SENSORS_NOZ", {"CYCLE": k % CYCLE_MOD, "DELTA_M": float(d_m[0])})]


def meas_plant_ack(req: MeasureRequest | str, reason: str, *, armed: bool) -> dict:
    """MEAS_PLANT_ACK: the answer ``reason`` to an authenticated measurement commit ``req`` (or to
    one the gate refused: ``req`` its reason)."""
    refused = isinstance(req, str)
    cycles = 0 if refused else min(req.run_cycles, 65535)  # type: ignore[union-attr]
    signal = 0 if refused or not 0 <= req.signal <= 2 else req.signal  # type: ignore[union-attr]
    return {"MEAS_REASON": dbc.enum_value("MEAS_PLANT_ACK", "MEAS_REASON", reason), "MEAS_SIGNAL": signal,
            "ARMED": int(armed), "RUN_CYCLES": cycles}


def report_signals(info: RunRecord, refused: dict[str, int]) -> dict:
    """PLANT_REPORT: the run's late commands and overruns (real time; the validity verdict's, inside the
    authenticated result) and what the command gate refused (``refused``: AUTH_FAIL, CONFLICTS, CTR_JUMPS)."""
    return {"LATE_CMDS": min(info.late_commands, 65535), "OVERRUNS": min(info.overruns, 255), **refused}


def result_frames(info: RunRecord, state: int, refused: dict[str, int], vehicle_crc: int) -> list[tuple[str, dict]]:
    """A run's result in sending order (SIM_RESULT_AUTH covers the four): SIM_MAX_ALPHA (the binary64
    Max α), SIM_RESULT with the CRC-32 of SIM_MAX_ALPHA's bytes (0 if Max α cannot be encoded, e.g.
    NaN), PLANT_REPORT (:func:`report_signals`), PLANT_REPORT_2 with ``vehicle_crc``, what the plant
    flew (:func:`plant_sim.vehicle.flown_crc`)."""
    alpha = {"MAX_ALPHA": info.max_alpha_rad}
    try:
        crc = dbc.payload_crc32(dbc.encode("SIM_MAX_ALPHA", alpha, saturate=True))
    except dbc.EncodeError:
        crc = 0
    return [("SIM_MAX_ALPHA", alpha), ("SIM_RESULT", result_signals(info, state, crc)),
            ("PLANT_REPORT", report_signals(info, refused)), ("PLANT_REPORT_2", {"VEHICLE_CRC": vehicle_crc})]


def result_signals(info: RunRecord, state: int, max_alpha_crc: int) -> dict:
    """SIM_RESULT: validity, end state, cycles run and the CRC-32 of the SIM_MAX_ALPHA sent before it."""
    return {"VALID": int(info.valid), "PLANT_STATE": state, "CYCLES": min(info.cycles, 65535),
            "MAX_ALPHA_CRC": max_alpha_crc}
