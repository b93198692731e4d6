"""The DBC contract (bus_defs/boost_sil.dbc) and its Python face (bus_defs.dbc, bus_defs.config).

Checks what docs/bus.md promises: senders and receivers, priorities, cycle times, E2E layout,
wire formats (LSBs, ranges, rounding), bus load, frame checking, cycle sets, parameter-table CRC,
and opening a bus from configuration.
"""

from __future__ import annotations

import argparse
import errno
import math
import re
import shutil
import struct
import subprocess
import sys
import uuid
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bus_defs import config, dbc

DOCS = Path(__file__).resolve().parent.parent / "docs" / "bus.md"
E2E_SIGNALS = ("E2E_CRC", "E2E_CTR")
NODES = {"PLANT", "FSW", "TUNER", "RECORDER"}


# ---------------------------------------------------------------------------- physical ranges
# What the simulation can reach, per signal, and why. bus_defs knows no physics: these numbers
# live here. Every one must encode strictly and decode within one LSB.


@dataclass(frozen=True)
class PhysicalRange:
    frame: str
    signal: str
    lo: float
    hi: float
    why: str


PHYSICAL_RANGES = [
    PhysicalRange("SENSORS_IMU", "THETA_M", -0.5, 0.5, "IMU attitude perturbation envelope (≥ ±0.5 rad)"),
    PhysicalRange("SENSORS_IMU", "DV_N", -8.0, 8.0, "normal ΔV per 10 ms, ≥ ±8 ft/s (≈ 25 g)"),
    PhysicalRange("SENSORS_NOZ", "DELTA_M", -0.12, 0.12, "nozzle angle past the ±6° (0.105 rad) stop"),
    PhysicalRange("ACT_CMD", "DELTA_C", -0.12, 0.12, "command; bucket limiter keeps it within ±6°"),
    PhysicalRange("FSW_TLM_1", "EXEC_TIME", 0, 20_000, "up to two 10 ms periods"),
    PhysicalRange("FSW_TLM_6", "LATENCY", 0, 20_000, "up to two 10 ms periods"),
    PhysicalRange("FSW_TLM_2", "ATT_ERR", -1.0, 1.0, "θc − θm, both within ±0.5 rad"),
    PhysicalRange("FSW_TLM_2", "THETA_LR", -0.5, 0.5, "≈ K_LR·α_ss with α within ±0.35 rad"),
    PhysicalRange("FSW_TLM_3", "OMEGA_FB", -2.0, 2.0, "KFB × rate estimate, rate within ±2 rad/s"),
    PhysicalRange("FSW_TLM_3", "BEND_OUT", -2.0, 2.0, "K_F·(e − ω_FB) filtered, before the ±6° limiter"),
    PhysicalRange("FSW_TLM_4", "JITTER", -10_000, 10_000, "± one period"),
    PhysicalRange("FSW_TLM_4", "OVERRUNS", 0, 6_000, "every cycle of a minute slipping"),
    PhysicalRange("FSW_TLM_6", "MAX_EXEC_TIME", 0, 20_000, "up to two periods"),
    PhysicalRange("FSW_TLM_5", "SAT_TOTAL", 0, 65_535, "saturating counter: every value is reachable"),
    PhysicalRange("FSW_TLM_5", "SAT_MASK", 0, 2 ** 14 - 1, "one bit per SATURATION_SIGNALS entry"),
    PhysicalRange("FSW_TLM_5", "SAT_CYCLE", 0, 255, "saturating counter of the cycle's clamps"),
    PhysicalRange("FSW_TLM_MEAS", "INJ", -0.1, 0.1, "injection: amplitudes sum to at most half the bucket limit"),
    PhysicalRange("FSW_TLM_MEAS", "LOOP_RETURN", -0.12, 0.12, "the law's command, within the bucket limiter"),
    PhysicalRange("MEAS_TONE", "FREQ", 0.0, 314.0, "a tone below the Nyquist frequency pi/T of the 10 ms law"),
    PhysicalRange("MEAS_TONE", "AMPLITUDE", 0.0, 0.0624, "a tone within the headroom (half the 0.105 rad bucket)"),
    PhysicalRange("MEAS_TONE", "PHASE", 0.0, 6.25, "a starting phase in [0, 2 pi)"),
    PhysicalRange("SIM_MAX_ALPHA", "MAX_ALPHA", 0.0, 0.35, "Max |α| of a run within the α envelope"),
    PhysicalRange("TRUTH_1", "SIM_TIME", 0.0, 3_600.0, "an hour of real time (≥ 60 s required)"),
    PhysicalRange("TRUTH_2", "ALPHA", -0.35, 0.35, "α envelope, 20° (spec ±0.35 rad)"),
    PhysicalRange("TRUTH_2", "ALPHA_W", -0.35, 0.35, "wind α envelope (the transient peaks at 1°)"),
    PhysicalRange("TRUTH_3", "THETA", -0.5, 0.5, "as θ_m"),
    PhysicalRange("TRUTH_3", "THETA_DOT", -2.0, 2.0, "pitch-rate envelope (spec ±2 rad/s)"),
    PhysicalRange("TRUTH_4", "GAMMA", -0.5, 0.5, "flight-path perturbation, as θ"),
    PhysicalRange("TRUTH_4", "DELTA", -0.12, 0.12, "as δ_m"),
    PhysicalRange("TRUTH_5", "DELTA_DOT", -1.0, 1.0, "rate limit 40°/s = 0.70 rad/s, spec ±1"),
    PhysicalRange("TRUTH_5", "DELTA_C_APPLIED", -0.12, 0.12, "as δc"),
    *(
        PhysicalRange(
            f"TRUTH_{6 + (i - 1) // 2}", f"Q{i}", -0.5, 0.5, "bending coordinate envelope (spec ±0.5 ft)"
        )
        for i in range(1, 8)
    ),
]

#: Units of physical quantities: every signal with one of these must be in PHYSICAL_RANGES.
PHYSICAL_UNITS = {"rad", "rad/s", "ft", "ft/s", "s", "us"}
#: Bookkeeping signals (enumerations, flags, counters, identifiers, checks) have no unit.
NO_UNIT = {None, ""}
#: Parameter slots carry the unit of the flight software's table (tests/test_params_wire.py).
PARAM_FRAME = "PARAM_SET"
#: Frames without an E2E header: all 64 bits are payload, checked end to end another way.
UNPROTECTED = {"PARAM_COMMIT", "PARAM_AUTH", "SIM_MAX_ALPHA", "SIM_CTRL_FV", "SIM_CTRL_AUTH", "SIM_RESULT_AUTH",
               "MEAS_COMMIT", "MEAS_AUTH", "FSW_REPORT_AUTH", "SEC_STATUS_AUTH", "PARAM_ACK_AUTH", "MEAS_ACK_AUTH",
               "MEAS_PLANT_ACK_AUTH", "STATUS_PLANT_AUTH"}


def _signal(frame: str, signal: str):  # type: ignore[no-untyped-def]
    return dbc.message(frame).get_signal_by_name(signal)


def _neutral_values(frame: str, param_index: int = 0) -> dict[str, object]:
    """A valid value (0 clipped into [min|max]) for every signal the frame needs."""
    values: dict[str, object] = {}
    for sig in dbc.message(frame).signals:
        if sig.name in E2E_SIGNALS:
            continue
        if sig.multiplexer_ids is not None and param_index not in sig.multiplexer_ids:
            continue
        if sig.choices:
            values[sig.name] = min(sig.choices)
            continue
        assert sig.minimum is not None and sig.maximum is not None, f"{frame}.{sig.name} has no range"
        values[sig.name] = min(max(0, sig.minimum), sig.maximum)
    if "PARAM_INDEX" in values and dbc.message(frame).is_multiplexed():
        values["PARAM_INDEX"] = param_index
    return values


def _round_trip(frame: str, signal: str, value: float) -> float:
    values = _neutral_values(frame)
    values[signal] = value
    return float(dbc.decode(frame, dbc.encode(frame, values, counter=3))[signal])


# ---------------------------------------------------------------------------- structure


def test_dbc_loads_strictly_with_the_four_nodes() -> None:
    db = dbc.load_db()
    assert {n.name for n in db.nodes} == NODES
    assert dbc.load_db() is db, "loaded once, cached"
    assert dbc.DBC_PATH.is_file()


def test_every_frame_is_classic_8_byte_standard_id() -> None:
    for name in dbc.frame_names():
        msg = dbc.message(name)
        assert msg.length == 8, name
        assert not msg.is_extended_frame and not msg.is_fd, name
        assert 0 <= msg.frame_id <= 0x7FF, name


def test_every_frame_has_one_sender_and_receivers() -> None:
    for name in dbc.frame_names():
        msg = dbc.message(name)
        assert len(msg.senders) == 1 and msg.senders[0] in NODES - {"RECORDER"}, name
        receivers = set(msg.receivers) - set(msg.senders)
        assert receivers, f"{name} has no receiver"
        assert receivers <= NODES, name


def test_every_signal_is_produced_and_consumed() -> None:
    for name in dbc.frame_names():
        msg = dbc.message(name)
        for sig in msg.signals:
            assert msg.senders, f"{name}.{sig.name} has no producer"
            consumers = set(sig.receivers) - set(msg.senders)
            assert consumers, f"{name}.{sig.name} has no consumer"
            assert "RECORDER" in consumers, f"the recorder must see {name}.{sig.name}"


def test_every_node_but_the_recorder_sends_and_receives() -> None:
    senders = {dbc.message(n).senders[0] for n in dbc.frame_names()}
    receivers = set().union(*(set(dbc.message(n).receivers) for n in dbc.frame_names()))
    assert senders == {"PLANT", "FSW", "TUNER"}
    assert receivers == NODES


PRIORITY_CLASSES = [
    ("run control and results", ("SIM_CTRL", "SIM_MAX_ALPHA", "SIM_RESULT", "PLANT_REPORT", "FSW_REPORT")),
    ("sensor data", ("SENSORS_",)),
    ("actuator command", ("ACT_CMD", "ACT_AUTH")),
    ("status", ("STATUS_", "FAULTS_", "SEC_STATUS")),
    ("telemetry and truth", ("FSW_TLM_", "TRUTH_")),
    ("parameters", ("PARAM_",)),
    ("measurement set-up", ("MEAS_",)),  # docs/measure.md: STANDBY only, after the parameters
]


def test_identifiers_order_the_priority_classes() -> None:
    classes: list[list[int]] = []
    for label, prefixes in PRIORITY_CLASSES:
        ids = [dbc.frame_id(n) for n in dbc.frame_names() if n.startswith(prefixes)]
        assert ids, label
        classes.append(ids)
    assert sum(len(c) for c in classes) == len(dbc.frame_names()), "every frame is in a class"
    labels = [label for label, _ in PRIORITY_CLASSES]
    for i in range(len(classes) - 1):
        assert max(classes[i]) < min(classes[i + 1]), f"{labels[i]} must win arbitration over {labels[i + 1]}"


def test_set_member_order_and_param_order() -> None:
    assert dbc.frame_id("PARAM_SET") < dbc.frame_id("PARAM_COMMIT"), "the last SET must precede its COMMIT"
    assert dbc.frame_id("PARAM_COMMIT") < dbc.frame_id("PARAM_AUTH"), "the COMMIT must precede its AUTH"
    for set_name in ("SENSORS", "FSW_TLM", "TRUTH"):
        frames = dbc.cycle_set_frames(set_name)
        assert frames == tuple(sorted(frames, key=dbc.frame_id))
        header = [s.name for s in dbc.message(frames[0]).signals]
        assert "CYCLE" in header, f"{set_name}: the lowest identifier (sent first) carries the full cycle"


# ---------------------------------------------------------------------------- cycle times


def _cyclic_10ms(name: str) -> bool:
    return name.startswith(("SENSORS_", "ACT_CMD", "ACT_AUTH", "FSW_TLM_", "TRUTH_"))


def _cyclic_100ms(name: str) -> bool:
    return name.startswith(("STATUS_", "FAULTS_", "SEC_STATUS"))


def test_cycle_times_match_the_rate_groups() -> None:
    for name in dbc.frame_names():
        if _cyclic_10ms(name):
            assert dbc.cycle_time(name) == 0.010, name
            assert dbc.message(name).send_type == "Cyclic", name
        elif _cyclic_100ms(name):
            assert dbc.cycle_time(name) == 0.100, name
        else:
            assert name in ("SIM_CTRL", "SIM_CTRL_FV", "SIM_CTRL_AUTH", "SIM_MAX_ALPHA", "SIM_RESULT",
                            "SIM_RESULT_AUTH", "PARAM_SET", "PARAM_COMMIT", "PARAM_AUTH",
                            "PARAM_ACK", "MEAS_ACK", "MEAS_PLANT_ACK", "MEAS_TONE", "MEAS_COMMIT",
                            "MEAS_AUTH", "PLANT_REPORT", "PLANT_REPORT_2", "FSW_REPORT", "FSW_REPORT_2", "FSW_REPORT_3",
                            "FSW_REPORT_AUTH", "PARAM_ACK_AUTH", "MEAS_ACK_AUTH", "MEAS_PLANT_ACK_AUTH"), name
            assert dbc.cycle_time(name) is None, f"{name} is on demand"
            assert dbc.message(name).send_type == "Spontaneous", name


def test_cycle_sets_group_the_multi_frame_10ms_data() -> None:
    assert set(dbc.cycle_set_frames("SENSORS")) == {"SENSORS_IMU", "SENSORS_NOZ"}
    assert dbc.cycle_set_frames("FSW_TLM") == tuple(f"FSW_TLM_{i}" for i in range(1, 7))
    assert dbc.cycle_set_frames("TRUTH") == tuple(f"TRUTH_{i}" for i in range(1, 10))
    for name in dbc.cycle_set_frames("SENSORS"):
        assert "CYCLE" in [s.name for s in dbc.message(name).signals], "sensor frames carry the full cycle"


# ---------------------------------------------------------------------------- E2E layout


def test_cyclic_and_control_frames_are_e2e_protected_in_profile2_layout() -> None:
    for name in dbc.frame_names():
        if name in UNPROTECTED:
            assert not dbc.is_protected(name)
            continue
        assert dbc.is_protected(name), name
        crc, ctr = _signal(name, "E2E_CRC"), _signal(name, "E2E_CTR")
        assert (crc.start, crc.length, crc.byte_order) == (0, 8, "little_endian"), name
        assert (ctr.start, ctr.length, ctr.byte_order) == (8, 4, "little_endian"), name


# ---------------------------------------------------------------------------- signal metadata


def test_every_signal_has_a_unit_and_a_range_that_encodes() -> None:
    for name in dbc.frame_names():
        for sig in dbc.message(name).signals:
            if name != PARAM_FRAME:
                assert sig.unit in PHYSICAL_UNITS | NO_UNIT, f"{name}.{sig.name} unit {sig.unit!r}"
            if sig.choices and len(sig.choices) == 1:
                # DBC [0|0] reads as "no range" (cantools: None); the value table bounds it
                assert (sig.minimum, sig.maximum) == (None, None), f"{name}.{sig.name}: [0|0]"
                continue
            assert sig.minimum is not None and sig.maximum is not None, f"{name}.{sig.name}"
            assert sig.minimum < sig.maximum, f"{name}.{sig.name}"
            if sig.name in E2E_SIGNALS or sig.is_multiplexer:
                continue
            index = sig.multiplexer_ids[0] if sig.multiplexer_ids else 0
            for extreme in (sig.minimum, sig.maximum):
                values = _neutral_values(name, index)
                values[sig.name] = extreme
                dbc.encode(name, values)  # must not raise: the DBC range fits the raw field


def test_enumerations_have_value_tables_inside_their_range() -> None:
    for name in dbc.frame_names():
        for sig in dbc.message(name).signals:
            if sig.choices:
                assert sig.unit in NO_UNIT, f"{name}.{sig.name}: an enumeration has no unit"
                assert sorted(sig.choices) == list(range(len(sig.choices))), f"{name}.{sig.name}: 0..n-1"
                if len(sig.choices) > 1:
                    assert min(sig.choices) == sig.minimum and max(sig.choices) == sig.maximum, (
                        f"{name}.{sig.name}"
                    )
                with pytest.raises(dbc.EncodeError, match="value table"):
                    dbc.encode(name, {**_neutral_values(name), sig.name: len(sig.choices)})


def test_physical_ranges_cover_every_physical_signal() -> None:
    listed = {(r.frame, r.signal) for r in PHYSICAL_RANGES}
    physical = {
        (name, sig.name)
        for name in dbc.frame_names()
        for sig in dbc.message(name).signals
        if sig.unit in PHYSICAL_UNITS and name != PARAM_FRAME
    }
    assert physical - listed == set(), "physical signals without a documented range"
    for frame, signal in listed:
        _signal(frame, signal)  # every listed signal exists


@pytest.mark.parametrize("rng", PHYSICAL_RANGES, ids=lambda r: f"{r.frame}.{r.signal}")
def test_physical_range_lies_inside_the_dbc_range(rng: PhysicalRange) -> None:
    sig = _signal(rng.frame, rng.signal)
    assert sig.minimum <= rng.lo and rng.hi <= sig.maximum, rng.why


@pytest.mark.parametrize("rng", PHYSICAL_RANGES, ids=lambda r: f"{r.frame}.{r.signal}")
@settings(max_examples=40, deadline=None)
@given(u=st.floats(min_value=0.0, max_value=1.0))
@example(u=0.0)
@example(u=1.0)
def test_reachable_values_encode_strictly_and_decode_within_half_an_lsb(rng: PhysicalRange, u: float) -> None:
    value = rng.lo + u * (rng.hi - rng.lo) if u not in (0.0, 1.0) else (rng.lo if u == 0.0 else rng.hi)
    lsb = _signal(rng.frame, rng.signal).scale
    decoded = _round_trip(rng.frame, rng.signal, value)
    assert abs(decoded - value) <= 0.5 * lsb + 1e-12 * max(1.0, abs(value))


@pytest.mark.parametrize("rng", PHYSICAL_RANGES, ids=lambda r: f"{r.frame}.{r.signal}")
def test_one_lsb_past_the_dbc_range_is_an_encode_error(rng: PhysicalRange) -> None:
    sig = _signal(rng.frame, rng.signal)
    above = math.inf if sig.is_float else sig.maximum + sig.scale  # a binary64's max + 1 is its max
    for past in (sig.minimum - sig.scale, above):
        values = _neutral_values(rng.frame)
        values[rng.signal] = past
        with pytest.raises(dbc.EncodeError):
            dbc.encode(rng.frame, values)


# ---------------------------------------------------------------------------- wire formats


@pytest.mark.parametrize(
    ("frame", "signal", "quantum"),
    [
        ("SENSORS_IMU", "THETA_M", 2.0**-16),
        ("SENSORS_IMU", "DV_N", 2.0**-8),
        ("SENSORS_NOZ", "DELTA_M", 2.0**-14),
    ],
)
def test_sensor_wire_lsb_is_the_sensor_quantum(frame: str, signal: str, quantum: float) -> None:
    sig = _signal(frame, signal)
    assert sig.scale == quantum and sig.offset == 0
    assert sig.is_signed and not sig.is_float


@pytest.mark.parametrize(
    ("frame", "signal"),
    [
        ("SENSORS_IMU", "THETA_M"),
        ("SENSORS_IMU", "DV_N"),
        ("SENSORS_NOZ", "DELTA_M"),
        ("ACT_CMD", "DELTA_C"),
        ("TRUTH_5", "DELTA_C_APPLIED"),
    ],
)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_quantised_values_cross_the_wire_bit_exactly(frame: str, signal: str, data: st.DataObject) -> None:
    sig = _signal(frame, signal)
    n = data.draw(st.integers(round(sig.minimum / sig.scale), round(sig.maximum / sig.scale)))
    assert _round_trip(frame, signal, n * sig.scale) == n * sig.scale


def test_commanded_and_applied_delta_c_share_one_lsb() -> None:
    assert _signal("ACT_CMD", "DELTA_C").scale == _signal("TRUTH_5", "DELTA_C_APPLIED").scale == 2.0**-20


@pytest.mark.parametrize(
    ("halves", "expected"), [(1, 0), (3, 2), (5, 2), (7, 4), (-1, 0), (-3, -2), (-5, -2)]
)
def test_encoding_rounds_half_to_even(halves: int, expected: int) -> None:
    lsb = 2.0**-16
    value = halves * lsb / 2  # exactly half-way between two LSBs
    assert _round_trip("SENSORS_IMU", "THETA_M", value) == expected * lsb


def test_encoding_rounds_to_nearest_off_the_tie() -> None:
    lsb = 2.0**-20
    assert _round_trip("ACT_CMD", "DELTA_C", 0.49 * lsb) == 0.0
    assert _round_trip("ACT_CMD", "DELTA_C", 0.51 * lsb) == lsb
    assert _round_trip("ACT_CMD", "DELTA_C", -0.51 * lsb) == -lsb


@settings(max_examples=30, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8))
def test_any_8_bytes_decode_for_every_frame(payload: bytes) -> None:
    for name in dbc.frame_names():
        dbc.decode(name, payload)  # never raises: every multiplexer value is defined


# ---------------------------------------------------------------------------- encode API


def test_encode_rejects_missing_unknown_nan_and_e2e_fields() -> None:
    good = _neutral_values("ACT_CMD")
    with pytest.raises(dbc.EncodeError):
        dbc.encode("ACT_CMD", {k: v for k, v in good.items() if k != "DELTA_C"})
    with pytest.raises(dbc.EncodeError):
        dbc.encode("ACT_CMD", {**good, "NOT_A_SIGNAL": 1})
    with pytest.raises(dbc.EncodeError):
        dbc.encode("ACT_CMD", {**good, "DELTA_C": math.nan})
    with pytest.raises(dbc.EncodeError):
        dbc.encode("ACT_CMD", {**good, "E2E_CTR": 1})
    with pytest.raises(KeyError, match="no frame"):
        dbc.encode("NO_SUCH_FRAME", {})


def test_saturate_clamps_to_the_dbc_range() -> None:
    values = {**_neutral_values("TRUTH_2"), "ALPHA": 3.0, "ALPHA_W": -3.0}
    decoded = dbc.decode("TRUTH_2", dbc.encode("TRUTH_2", values, saturate=True))
    assert decoded["ALPHA"] == 0.5 and decoded["ALPHA_W"] == -0.5


def test_enumerations_encode_by_label_and_decode_to_integers() -> None:
    values = {**_neutral_values("SIM_CTRL"), "CMD": "RESET", "CONDITION": "NOMINAL", "CASE_NUM": 4}
    decoded = dbc.decode("SIM_CTRL", dbc.encode("SIM_CTRL", values))
    assert decoded["CMD"] == dbc.enum_value("SIM_CTRL", "CMD", "RESET") == 1
    assert dbc.enum_label("SIM_CTRL", "CONDITION", int(decoded["CONDITION"])) == "NOMINAL"
    with pytest.raises(dbc.EncodeError):
        dbc.encode("SIM_CTRL", {**values, "CONDITION": 1})  # no condition but NOMINAL exists yet
    assert [dbc.enum_label("PARAM_ACK", "REASON", i) for i in range(9)] == [
        "OK",
        "BAD_INDEX",
        "OUT_OF_RANGE",
        "NOT_FINITE",
        "NOT_IN_STANDBY",
        "INCOMPLETE_TABLE",
        "STALE_FRESHNESS",
        "NOT_AUTHENTICATED",
        "ROLLBACK",
    ]


def test_encoder_counters_advance_per_frame_and_skip_failed_encodes() -> None:
    enc = dbc.Encoder()
    counters = [enc.encode("SENSORS_NOZ", _neutral_values("SENSORS_NOZ"))[1] & 0xF for _ in range(18)]
    assert counters == [k % 16 for k in range(18)]
    with pytest.raises(dbc.EncodeError):
        enc.encode("SENSORS_NOZ", {"CYCLE": 0, "DELTA_M": 9.0})
    assert enc.encode("SENSORS_NOZ", _neutral_values("SENSORS_NOZ"))[1] & 0xF == 18 % 16
    assert enc.encode("ACT_CMD", _neutral_values("ACT_CMD"))[1] & 0xF == 0, "independent per frame"


# ---------------------------------------------------------------------------- receiver


def _msg(fid: int, data: bytes, **kw: bool) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


def test_receiver_classifies_bad_frames_and_counts_them() -> None:
    rx = dbc.Receiver(node="FSW")
    good = dbc.encode("ACT_CMD", _neutral_values("ACT_CMD"))
    assert rx.check(_msg(0x7FF, bytes(8))).status is dbc.FrameCheck.UNKNOWN_ID
    assert (
        rx.check(_msg(dbc.frame_id("SIM_CTRL"), bytes(8), is_extended_id=True)).status
        is dbc.FrameCheck.UNKNOWN_ID
    )
    sim = dbc.encode("SIM_CTRL", _neutral_values("SIM_CTRL"))
    assert rx.check(_msg(dbc.frame_id("SIM_CTRL"), sim[:7])).status is dbc.FrameCheck.WRONG_DLC
    assert (
        rx.check(_msg(dbc.frame_id("SIM_CTRL"), b"", is_remote_frame=True)).status is dbc.FrameCheck.WRONG_DLC
    )
    assert rx.check(_msg(dbc.frame_id("SIM_CTRL"), sim)).status is dbc.FrameCheck.OK
    ignored = rx.check(_msg(dbc.frame_id("ACT_CMD"), good))  # sent by the FSW itself
    assert ignored.status is dbc.FrameCheck.IGNORED and ignored.values is None
    assert rx.check(_msg(0, b"", is_error_frame=True)).status is dbc.FrameCheck.IGNORED
    assert rx.faults == dbc.FaultCounters(unknown_id=2, wrong_dlc=2)


def test_fault_counters_saturate_into_a_faults_frame() -> None:
    faults = dbc.FaultCounters(lost=1000, stale=3, crc=255, counter=256, unknown_id=0, wrong_dlc=7)
    signals = faults.as_signals()
    assert signals == {
        "LOST": 255,
        "STALE": 3,
        "CRC_ERR": 255,
        "CTR_ERR": 255,
        "UNKNOWN_ID": 0,
        "WRONG_DLC": 7,
        "SATURATED": 1,
    }
    decoded = dbc.decode("FAULTS_FSW", dbc.encode("FAULTS_FSW", signals))
    assert {k: decoded[k] for k in signals} == signals
    exact = dbc.FaultCounters(lost=255, stale=200, out_of_cycle=55).as_signals()
    assert exact["SATURATED"] == 0 and exact["STALE"] == 255  # the cycle gate's refusals are STALE
    assert dbc.FaultCounters(stale=200, out_of_cycle=56).as_signals()["SATURATED"] == 1


def test_receiver_rejects_an_unknown_node() -> None:
    with pytest.raises(ValueError, match="unknown node"):
        dbc.Receiver(node="GROUND")


# ---------------------------------------------------------------------------- cycle sets


def _set_frames(set_name: str, cycle: int) -> dict[str, can.Message]:
    enc = dbc.Encoder()
    out = {}
    for name in dbc.cycle_set_frames(set_name):
        values = _neutral_values(name)
        if "CYCLE" in values:
            values["CYCLE"] = cycle
        if "CYCLE_TAG" in values:
            values["CYCLE_TAG"] = cycle & 0xF
        out[name] = enc.message(name, values)
    return out


@pytest.mark.parametrize("set_name", ["SENSORS", "FSW_TLM", "TRUTH"])
def test_a_set_completes_once_all_its_frames_of_one_cycle_arrived(set_name: str) -> None:
    rx, asm = dbc.Receiver(), dbc.CycleAssembler(set_name)
    frames = list(_set_frames(set_name, 1234).values())
    results = [asm.add(rx.check(m)) for m in frames]
    assert results[:-1] == [None] * (len(frames) - 1)
    done = results[-1]
    assert done is not None and done.cycle == 1234
    expected = {s.name for n in dbc.cycle_set_frames(set_name) for s in dbc.message(n).signals} - {
        "E2E_CRC",
        "E2E_CTR",
        "CYCLE_TAG",
    }
    assert set(done.values) == expected
    assert asm.incomplete == 0


def test_sensor_set_completes_in_either_order_and_a_missing_frame_abandons_it() -> None:
    asm, rx = dbc.CycleAssembler("SENSORS"), dbc.Receiver()
    k7 = _set_frames("SENSORS", 7)
    assert asm.add(rx.check(k7["SENSORS_NOZ"])) is None
    done = asm.add(rx.check(k7["SENSORS_IMU"]))
    assert done is not None and done.cycle == 7
    rx = dbc.Receiver()
    assert asm.add(rx.check(_set_frames("SENSORS", 8)["SENSORS_IMU"])) is None  # cycle 8: NOZ never comes
    rx = dbc.Receiver()
    k9 = _set_frames("SENSORS", 9)
    assert asm.add(rx.check(k9["SENSORS_IMU"])) is None
    assert asm.incomplete == 1
    done = asm.add(rx.check(k9["SENSORS_NOZ"]))
    assert done is not None and done.cycle == 9


def test_a_tag_of_another_cycle_abandons_the_set() -> None:
    asm, rx = dbc.CycleAssembler("TRUTH"), dbc.Receiver()
    k1, k2 = _set_frames("TRUTH", 1), _set_frames("TRUTH", 2)
    asm.add(rx.check(k1["TRUTH_1"]))
    asm.add(rx.check(k1["TRUTH_2"]))
    rx_b = dbc.Receiver()
    assert asm.add(rx_b.check(k2["TRUTH_3"])) is None  # belongs to cycle 2: set 1 is dropped
    assert asm.incomplete == 1
    results = [asm.add(rx_b.check(m)) for n, m in k2.items() if n != "TRUTH_3"]
    assert results[-1] is not None and results[-1].cycle == 2


def test_rejected_frames_never_enter_a_set() -> None:
    asm = dbc.CycleAssembler("SENSORS")
    bad = dbc.Received(dbc.FrameCheck.REPEATED, dbc.frame_id("SENSORS_IMU"), "SENSORS_IMU", {"CYCLE": 1})
    assert asm.add(bad) is None and asm.incomplete == 0


# ---------------------------------------------------------------------------- parameters


def test_param_set_multiplexes_32_float32_slots() -> None:
    for index in range(32):
        sig = _signal("PARAM_SET", dbc.param_signal(index))
        assert sig.is_float and sig.length == 32 and sig.multiplexer_ids == [index]
    with pytest.raises(KeyError):
        dbc.param_signal(32)


def test_param_values_travel_as_little_endian_binary32_and_nan_is_encodable() -> None:
    for index, value in [(0, 0.1), (5, 1.5e-3), (31, 123456.789), (9, math.nan)]:
        values = {"PARAM_TXN": 7, "PARAM_INDEX": index, dbc.param_signal(index): value}
        payload = dbc.encode("PARAM_SET", values, counter=index)
        assert payload[4:8] == struct.pack("<f", value), "the FSW must be able to see a NaN"


def test_table_crc_is_crc32_of_the_wire_bytes_in_index_order() -> None:
    table = [1.25, 0.5, 0.1, 3.0]  # K_F, ZERO, POLE1, POLE2: inside their ranges either way round
    wire = b"".join(
        dbc.encode("PARAM_SET", {"PARAM_TXN": 1, "PARAM_INDEX": i, dbc.param_signal(i): v})[4:8]
        for i, v in enumerate(table)
    )
    assert dbc.param_table_crc(table) == zlib.crc32(wire)
    assert dbc.param_table_crc([1.0]) == zlib.crc32(b"\x00\x00\x80\x3f") == 0xACA16A6A
    assert dbc.param_table_crc(table) != dbc.param_table_crc(table[::-1])
    commit = {"PARAM_COUNT": 16, "ROLLBACK": 1, "TABLE_VERSION": 0xFFFF, "FRESHNESS": 0xFFFFFFFF}
    assert dbc.decode("PARAM_COMMIT", dbc.encode("PARAM_COMMIT", commit)) == commit
    auth = {"AUTH_MAC": 0xFEDCBA9876543210}
    assert dbc.decode("PARAM_AUTH", dbc.encode("PARAM_AUTH", auth)) == auth


# ---------------------------------------------------------------------------- bus load


def test_worst_case_frame_length_is_135_bits_for_8_bytes() -> None:
    assert dbc.worst_case_frame_bits(8) == 135
    assert dbc.worst_case_frame_bits(0) == 55
    assert dbc.worst_case_frame_bits(8, extended=True) == 160


def test_bus_load_at_1_mbit_is_well_under_half_and_documented() -> None:
    load = dbc.bus_load(1_000_000)
    n10 = sum(1 for n in dbc.frame_names() if _cyclic_10ms(n))
    n100 = sum(1 for n in dbc.frame_names() if _cyclic_100ms(n))
    assert load == pytest.approx(135 * (n10 / 0.010 + n100 / 0.100) / 1e6)
    assert load < 0.5
    text = DOCS.read_text(encoding="utf-8")
    assert f"{100 * load:.2f} %" in text, "docs/bus.md must print the bus load computed from the DBC"
    assert dbc.bus_load(500_000) == pytest.approx(2 * load)


def test_docs_list_every_frame_with_its_identifier() -> None:
    text = DOCS.read_text(encoding="utf-8")
    for name in dbc.frame_names():
        assert re.search(rf"\b{name}\b.*0x{dbc.frame_id(name):03X}", text), f"{name} missing from docs/bus.md"


# ---------------------------------------------------------------------------- opening a bus


@pytest.fixture
def virtual_config() -> config.BusConfig:
    return config.BusConfig(interface="virtual", channel=f"test-{uuid.uuid4().hex}")


@pytest.fixture
def open_buses() -> Iterator[list[can.BusABC]]:
    buses: list[can.BusABC] = []
    yield buses
    for bus in buses:
        bus.shutdown()


def test_open_bus_virtual_round_trips_every_frame(
    virtual_config: config.BusConfig, open_buses: list[can.BusABC]
) -> None:
    tx = config.open_bus(virtual_config)
    rx = config.open_bus(virtual_config)
    open_buses += [tx, rx]
    enc, receiver = dbc.Encoder(), dbc.Receiver(node="RECORDER")
    for name in dbc.frame_names():
        values = _neutral_values(name)
        tx.send(enc.message(name, values))
        got = rx.recv(timeout=1.0)
        assert got is not None, name
        checked = receiver.check(got)
        assert checked.status is dbc.FrameCheck.OK and checked.name == name
        assert checked.values is not None
        assert {k: checked.values[k] for k in values} == pytest.approx(values)


def test_receive_own_messages_is_passed_through(
    virtual_config: config.BusConfig, open_buses: list[can.BusABC]
) -> None:
    bus = config.open_bus(virtual_config, receive_own_messages=True)
    open_buses.append(bus)
    bus.send(dbc.can_message("PARAM_COMMIT", bytes(8)))
    got = bus.recv(timeout=1.0)
    assert got is not None and got.arbitration_id == dbc.frame_id("PARAM_COMMIT")


def test_socketcan_with_a_bad_channel_gives_a_clear_error() -> None:
    cfg = config.BusConfig(interface="socketcan", channel="nosuchcan7")
    with pytest.raises(config.BusOpenError) as info:
        config.open_bus(cfg)
    text = str(info.value)
    assert "socketcan channel nosuchcan7" in text
    assert "acldt vcan up" in text and "UML fallback" in text


@pytest.mark.parametrize(
    ("error", "fragment"),
    [
        (OSError(errno.ENODEV, "No such device"), "socketcan channel vcan0 not found: run `acldt vcan up`"),
        (OSError(errno.EAFNOSUPPORT, "Address family not supported"), "no SocketCAN (AF_CAN) support"),
        (can.CanInterfaceNotImplementedError("nope"), "interface 'socketcan' is not available"),
    ],
)
def test_open_errors_are_explained(monkeypatch: pytest.MonkeyPatch, error: Exception, fragment: str) -> None:
    def fail(**_: object) -> can.BusABC:
        raise error

    monkeypatch.setattr(can, "Bus", fail)
    with pytest.raises(config.BusOpenError, match=re.escape(fragment)):
        config.open_bus(config.BusConfig())


def test_unknown_interface_is_a_clear_error() -> None:
    with pytest.raises(config.BusOpenError, match="'nosuchiface' is not available"):
        config.open_bus(config.BusConfig(interface="nosuchiface", channel="x"))


def test_config_comes_from_cli_then_environment_then_defaults() -> None:
    assert config.BusConfig.from_env({}) == config.BusConfig("socketcan", "vcan0")
    env = {config.ENV_INTERFACE: "virtual", config.ENV_CHANNEL: "bench"}
    assert config.BusConfig.from_env(env) == config.BusConfig("virtual", "bench")
    parser = argparse.ArgumentParser()
    config.add_bus_arguments(parser)
    assert config.BusConfig.from_args(parser.parse_args([]), env) == config.BusConfig("virtual", "bench")
    args = parser.parse_args(["--can-channel", "vcan1"])
    assert config.BusConfig.from_args(args, env) == config.BusConfig("virtual", "vcan1")
    args = parser.parse_args(["--can-interface", "socketcan"])
    assert config.BusConfig.from_args(args, {}) == config.BusConfig("socketcan", "vcan0")


def test_config_rejects_empty_names() -> None:
    with pytest.raises(ValueError):
        config.BusConfig(interface=" ")
    with pytest.raises(ValueError):
        config.BusConfig(channel="")


# ---------------------------------------------------------------------------- facts from the DBC


def test_cycle_and_tag_moduli_come_from_the_dbc_signal_lengths() -> None:
    cycle_signals = [
        (name, sig) for name in dbc.frame_names() for sig in dbc.message(name).signals
        if sig.name in ("CYCLE", "CYCLE_ECHO")
    ]
    assert cycle_signals
    for name, sig in cycle_signals:
        assert dbc.counter_modulus(name, sig.name) == 1 << sig.length == 65536, name
    for set_name in ("FSW_TLM", "TRUTH"):
        for name in dbc.cycle_set_frames(set_name)[1:]:
            assert dbc.counter_modulus(name, "CYCLE_TAG") == 1 << dbc.signal(name, "CYCLE_TAG").length == 16
    with pytest.raises(ValueError, match="not an unsigned integer counter"):
        dbc.counter_modulus("ACT_CMD", "DELTA_C")


def test_the_assembler_tags_cycles_modulo_the_dbc_tag_width() -> None:
    modulus = dbc.counter_modulus("TRUTH_2", "CYCLE_TAG")
    rx, asm = dbc.Receiver(), dbc.CycleAssembler("TRUTH")
    frames = _set_frames("TRUTH", 65535)
    done = [asm.add(rx.check(m)) for m in frames.values()][-1]
    assert done is not None and done.cycle == 65535
    assert frames["TRUTH_2"].data[1] >> 4 == 65535 % modulus


def test_frame_check_extends_the_e2e_status_without_repeating_it() -> None:
    e2e_names = [s.name for s in dbc.e2e.E2EStatus]
    assert [c.name for c in dbc.FrameCheck][: len(e2e_names)] == e2e_names
    for status in dbc.e2e.E2EStatus:
        assert dbc.FrameCheck[status.name].value == status.value
    assert {c.name for c in dbc.FrameCheck} - set(e2e_names) == {"WRONG_DLC", "UNKNOWN_ID", "IGNORED", "OUT_OF_CYCLE"}


# ---------------------------------------------------------------------------- a DBC the tools accept

C_KEYWORDS = set(
    "auto break case char const continue default do double else enum extern float for goto if inline int "
    "long register restrict return short signed sizeof static struct switch typedef union unsigned void "
    "volatile while _Bool _Complex _Imaginary bool true false".split()
)


def test_no_frame_or_signal_name_is_a_c_keyword() -> None:
    for name in dbc.frame_names():
        assert name.lower() not in C_KEYWORDS, name
        for sig in dbc.message(name).signals:
            assert sig.name.lower() not in C_KEYWORDS, f"{name}.{sig.name}"


def _cantools(*args: str, cwd: Path | None = None) -> bytes:
    """The standard output of the ``cantools`` command line (as a user runs it), as bytes."""
    proc = subprocess.run([sys.executable, "-m", "cantools", *args], cwd=cwd, capture_output=True, check=False,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")
    return proc.stdout


def test_the_dbc_is_ascii_so_every_tool_reads_the_same_text() -> None:
    # cantools and CANdb++ read a DBC as cp1252, editors often as UTF-8: ASCII reads the same in all
    raw = dbc.DBC_PATH.read_bytes()
    bad = [(n, line) for n, line in enumerate(raw.splitlines(), 1) if not line.isascii()]
    assert not bad, f"non-ASCII DBC lines (docs/bus.md, 'Encoding'): {bad[:3]}"
    import cantools

    as_utf8 = cantools.database.load_file(dbc.DBC_PATH, database_format="dbc", encoding="utf-8")
    for ours, theirs in zip(dbc.load_db().messages, as_utf8.messages, strict=True):
        assert ours.comment == theirs.comment
        assert [s.comment for s in ours.signals] == [s.comment for s in theirs.signals]


def test_every_frame_and_signal_is_commented() -> None:
    for name in dbc.frame_names():
        assert dbc.message(name).comment, name
        for sig in dbc.message(name).signals:
            assert sig.comment and sig.comment.strip(), f"{name}.{sig.name} has no comment"


def test_cantools_dump_shows_no_garbled_character() -> None:
    out = _cantools("dump", str(dbc.DBC_PATH))
    text = out.decode("ascii")  # raises on any byte past ASCII (a mis-decoded Greek letter is two)
    assert "PARAM_SET" in text and "SEC_STATUS" in text
    assert not re.search(r"[\x00-\x08\x0b-\x1f\x7f]", text), "control characters in the dump"


def test_cantools_generated_c_source_compiles_with_warnings_as_errors(tmp_path: Path) -> None:
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc is not installed (tools/setup.sh installs it): cannot compile the generated C source")
    _cantools("generate_c_source", str(dbc.DBC_PATH), cwd=tmp_path)
    header = (tmp_path / "boost_sil.h").read_bytes().decode("ascii")  # the comments too: nothing garbled
    proc = subprocess.run(
        [gcc, "-c", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "boost_sil.c", "-o", "boost_sil.o"],
        cwd=tmp_path, capture_output=True, text=True, check=False, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "double max_alpha;" in header, "MAX_ALPHA is one binary64 signal"
    assert "case_num" in header
    # the parameter slots carry the flight software's ranges, not the whole binary32 range (spares do)
    for name in dbc.param_signals():
        member = re.search(rf"Range: ([^\n]*)\n(?:[^\n]*\n){{3}} +float {name.lower()};", header)
        assert member, name
        assert ("e+38" in member[1]) == name.startswith("SPARE_"), f"{name}: {member[1]}"


def test_decoded_signals_carry_only_physical_units() -> None:
    pseudo = {"enum", "id", "crc", "count", "bits", "param", "bool", "cycle", "mac"}
    for name in dbc.frame_names():
        for sig in dbc.message(name).signals:
            assert (sig.unit or "") not in pseudo, f"{name}.{sig.name} has the pseudo-unit {sig.unit!r}"


def test_shared_value_tables_are_declared_once_and_used_verbatim() -> None:
    tables = dbc.load_db().dbc.value_tables
    assert {"FSW_MODE", "PLANT_STATE", "SIM_MODE", "NOISE", "POINT", "CONDITION"} <= set(tables)
    by_signal: dict[str, list[dict[int, str]]] = {}
    for name in dbc.frame_names():
        for sig in dbc.message(name).signals:
            if sig.choices:
                by_signal.setdefault(sig.name, []).append({int(k): str(v) for k, v in sig.choices.items()})
    for signal_name, uses in by_signal.items():
        if len(uses) > 1:
            assert signal_name in tables, f"{signal_name} repeats in {len(uses)} frames: make it a VAL_TABLE_"
    for table_name, table in tables.items():
        expected = {int(k): str(v) for k, v in table.items()}
        assert by_signal.get(table_name), f"VAL_TABLE_ {table_name} is used by no signal"
        for choices in by_signal[table_name]:
            assert choices == expected, f"{table_name}: a VAL_ differs from its VAL_TABLE_"
    status = dbc.encode("STATUS_FSW", {**_neutral_values("STATUS_FSW"), "FSW_MODE": "RUN"})
    assert dbc.message("STATUS_FSW").decode(status)["FSW_MODE"] == "RUN", "labels decode"


def test_enumerations_list_only_what_exists() -> None:
    assert _signal("SIM_CTRL", "CONDITION").choices == {0: "NOMINAL"}
    assert _signal("STATUS_PLANT", "CONDITION").choices == {0: "NOMINAL"}
    choices = _signal("SIM_CTRL", "CMD").choices
    assert [str(choices[k]) for k in sorted(choices)] == ["NOP", "RESET", "START", "STOP"], "no STEP: not implemented"


# ---------------------------------------------------------------------------- Max α, vouched for


def _result_frames(max_alpha: float, *, corrupt: int | None = None) -> tuple[can.Message, can.Message]:
    enc = dbc.Encoder()
    value = enc.encode("SIM_MAX_ALPHA", {"MAX_ALPHA": max_alpha})
    check = dbc.payload_crc32(value)
    if corrupt is not None:
        value = bytes(b ^ (1 << corrupt % 8) if i == corrupt // 8 else b for i, b in enumerate(value))
    result = enc.message("SIM_RESULT", {"VALID": 1, "PLANT_STATE": "STOPPED", "CYCLES": 500, "MAX_ALPHA_CRC": check})
    return dbc.can_message("SIM_MAX_ALPHA", value), result


@settings(max_examples=50, deadline=None)
@given(value=st.floats(min_value=0.0, max_value=1e300, allow_nan=False))
@example(value=0.0)
@example(value=0.017453292519943295)
@example(value=math.nextafter(0.0, 1.0))
def test_max_alpha_decodes_to_the_float_the_plant_sent(value: float) -> None:
    value_msg, result_msg = _result_frames(value)
    assert bytes(value_msg.data) == struct.pack("<d", value)
    rx, pair = dbc.Receiver(node="TUNER"), dbc.CheckedPair()
    assert pair.add(rx.check(value_msg)) is None
    got = pair.add(rx.check(result_msg))
    assert got is not None and got.verified
    assert float.hex(float(got.value["MAX_ALPHA"])) == float.hex(value)  # type: ignore[index]
    assert got.check["CYCLES"] == 500


@pytest.mark.parametrize("bit", [0, 7, 31, 52, 62, 63])
def test_a_corrupted_max_alpha_frame_is_refused(bit: int) -> None:
    value_msg, result_msg = _result_frames(0.0123, corrupt=bit)
    rx, pair = dbc.Receiver(node="TUNER"), dbc.CheckedPair()
    pair.add(rx.check(value_msg))
    got = pair.add(rx.check(result_msg))
    assert got is not None and not got.verified and got.value is None
    assert pair.refused == 1


def test_a_missing_or_stale_max_alpha_frame_is_refused() -> None:
    rx, pair = dbc.Receiver(node="TUNER"), dbc.CheckedPair()
    old_value, _ = _result_frames(0.01)
    _, result = _result_frames(0.02)
    got = pair.add(rx.check(result))
    assert got is not None and not got.verified, "no value frame at all"
    rx = dbc.Receiver(node="TUNER")
    pair.add(rx.check(old_value))  # a value of another run
    got = pair.add(rx.check(result))
    assert got is not None and not got.verified and pair.refused == 2
    value, result = _result_frames(0.03)
    pair.add(dbc.Receiver(node="TUNER").check(value))
    got = pair.add(dbc.Receiver(node="TUNER").check(result))
    assert got is not None and got.verified
    assert pair.add(dbc.Receiver(node="TUNER").check(result)) is not None
    assert pair.refused == 3, "a value frame is used once"


def test_the_max_alpha_frame_comes_first_and_only_its_check_frame_is_e2e_protected() -> None:
    assert dbc.frame_id("SIM_MAX_ALPHA") < dbc.frame_id("SIM_RESULT")
    sig = _signal("SIM_MAX_ALPHA", "MAX_ALPHA")
    assert sig.is_float and sig.length == 64 and (sig.start, sig.byte_order) == (0, "little_endian")
    assert not dbc.is_protected("SIM_MAX_ALPHA") and dbc.is_protected("SIM_RESULT")


def test_cantools_decode_of_a_candump_line_names_the_parameter() -> None:
    payload = dbc.encode("PARAM_SET", {"PARAM_TXN": 3, "PARAM_INDEX": 0, dbc.param_signal(0): 1.9824})
    line = f"(1.000000) vcan0 {dbc.frame_id('PARAM_SET'):03X}#{payload.hex().upper()}\n"
    proc = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(dbc.DBC_PATH)],
        input=line, capture_output=True, text=True, check=True, timeout=60,
    )
    assert re.search(r"K_F: 1\.98", proc.stdout), proc.stdout
    assert "VALUE_" not in proc.stdout
