"""E2E protection (AUTOSAR profile 2 via cantools): CRC, counter, receiver classification.

Pins the wire format with an independent CRC-8/AUTOSAR implementation, and checks the receiver
state machine directly and through python-can's in-process ``virtual`` bus.
"""

from __future__ import annotations

import itertools
import uuid
from collections.abc import Iterator

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus_defs import dbc, e2e

PAYLOAD = st.binary(min_size=8, max_size=8)
DATA_ID = st.integers(min_value=0, max_value=255)
COUNTER = st.integers(min_value=0, max_value=15)


def crc8_autosar(data: bytes) -> int:
    """Reference CRC-8/AUTOSAR (poly 0x2F, init 0xFF, no reflection, xorout 0xFF), bitwise."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_reference_crc_has_the_catalogue_check_value() -> None:
    # CRC catalogue (reveng) CRC-8/AUTOSAR: check = 0xDF for "123456789".
    assert crc8_autosar(b"123456789") == 0xDF


@given(PAYLOAD, DATA_ID)
def test_crc_is_crc8_autosar_over_bytes_1_to_7_then_data_id(payload: bytes, data_id: int) -> None:
    assert e2e.compute_crc(payload, data_id) == crc8_autosar(payload[1:] + bytes([data_id]))


@given(PAYLOAD, DATA_ID, COUNTER)
def test_protect_writes_crc_in_byte0_counter_in_low_nibble_of_byte1(
    payload: bytes, data_id: int, ctr: int
) -> None:
    out = e2e.protect(payload, data_id, ctr)
    assert out[2:] == payload[2:]
    assert out[1] >> 4 == payload[1] >> 4, "the high nibble of byte 1 belongs to the signals"
    assert e2e.counter_of(out) == ctr
    assert out[0] == crc8_autosar(out[1:] + bytes([data_id]))
    assert e2e.verify_crc(out, data_id)


@given(PAYLOAD, DATA_ID, COUNTER)
def test_round_trip_is_ok(payload: bytes, data_id: int, ctr: int) -> None:
    result = e2e.CounterChecker().check("F", e2e.protect(payload, data_id, ctr), data_id)
    assert result == e2e.E2EResult(e2e.E2EStatus.OK, ctr)
    assert result.accepted


@settings(max_examples=25)
@given(PAYLOAD, DATA_ID, COUNTER)
def test_every_single_bit_flip_is_a_crc_error(payload: bytes, data_id: int, ctr: int) -> None:
    good = e2e.protect(payload, data_id, ctr)
    for bit in range(64):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        result = e2e.CounterChecker().check("F", bytes(bad), data_id)
        assert result.status is e2e.E2EStatus.CRC_ERROR, f"flip of bit {bit} not detected"
        assert not result.accepted


@given(PAYLOAD, DATA_ID, DATA_ID)
def test_another_data_id_is_a_crc_error(payload: bytes, sent_id: int, expected_id: int) -> None:
    if sent_id == expected_id:
        return
    frame = e2e.protect(payload, sent_id, 3)
    assert e2e.CounterChecker().check("F", frame, expected_id).status is e2e.E2EStatus.CRC_ERROR


def _frames(data_id: int, counters: list[int]) -> Iterator[bytes]:
    for c in counters:
        yield e2e.protect(bytes(8), data_id, c)


def test_repeated_counter_is_detected_and_not_accepted() -> None:
    checker = e2e.CounterChecker()
    first, again = _frames(7, [4, 4])
    assert checker.check("F", first, 7).status is e2e.E2EStatus.OK
    result = checker.check("F", again, 7)
    assert result.status is e2e.E2EStatus.REPEATED
    assert not result.accepted
    assert checker.last_counter("F") == 4


@pytest.mark.parametrize("jump", range(2, 16))
def test_a_jump_of_n_reports_n_minus_1_lost(jump: int) -> None:
    checker = e2e.CounterChecker()
    start = 13
    first, later = _frames(9, [start, (start + jump) % 16])
    checker.check("F", first, 9)
    result = checker.check("F", later, 9)
    assert result.status is e2e.E2EStatus.LOST
    assert result.lost == jump - 1
    assert result.accepted, "a frame after a gap is fresh data"


def test_counter_wraps_15_to_0_without_error() -> None:
    checker = e2e.CounterChecker()
    counters = [c % 16 for c in range(10, 45)]
    statuses = [checker.check("F", f, 1).status for f in _frames(1, counters)]
    assert statuses == [e2e.E2EStatus.OK] * len(counters)


def test_crc_error_leaves_the_counter_history_alone() -> None:
    checker = e2e.CounterChecker()
    a, b = _frames(2, [5, 6])
    checker.check("F", a, 2)
    corrupted = bytes([b[0] ^ 0xFF]) + b[1:]
    assert checker.check("F", corrupted, 2).status is e2e.E2EStatus.CRC_ERROR
    assert checker.check("F", b, 2).status is e2e.E2EStatus.OK


def test_frames_are_tracked_independently_and_reset_forgets() -> None:
    checker = e2e.CounterChecker()
    for key, ctr in [("A", 0), ("B", 9), ("A", 1), ("B", 10)]:
        assert checker.check(key, e2e.protect(bytes(8), 1, ctr), 1).status is e2e.E2EStatus.OK
    checker.reset("A")
    assert checker.last_counter("A") is None
    assert checker.check("A", e2e.protect(bytes(8), 1, 7), 1).status is e2e.E2EStatus.OK
    checker.reset()
    assert checker.last_counter("B") is None


def test_short_payload_and_bad_data_id_are_rejected() -> None:
    assert e2e.CounterChecker().check("F", b"\x00", 1).status is e2e.E2EStatus.CRC_ERROR
    assert not e2e.verify_crc(b"\x00", 1)
    with pytest.raises(ValueError):
        e2e.protect(b"\x00", 1, 0)
    with pytest.raises(ValueError):
        e2e.compute_crc(bytes(8), 256)


# ---------------------------------------------------------------------------- with the DBC


def test_data_ids_come_from_the_dbc_and_are_unique() -> None:
    ids = {name: e2e.data_id_of(dbc.message(name)) for name in dbc.frame_names()}
    protected = {n: i for n, i in ids.items() if i is not None}
    assert len(set(protected.values())) == len(protected), "data IDs must be unique per frame"
    assert all(0 <= i <= 255 for i in protected.values())
    assert ids["PARAM_COMMIT"] is None


def test_encode_matches_cantools_apply_profile2_crc() -> None:
    payload = dbc.encode(
        "ACT_CMD",
        {"FSW_MODE": "RUN", "MAG_LIM": 1, "BUCKET_LIM": 0, "CYCLE_ECHO": 300, "DELTA_C": -0.05},
        counter=11,
    )
    from cantools.autosar.end_to_end import apply_profile2_crc

    data_id = e2e.data_id_of(dbc.message("ACT_CMD"))
    assert data_id is not None
    assert bytes(apply_profile2_crc(payload, data_id) or b"") == payload
    assert e2e.counter_of(payload) == 11


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    channel = f"e2e-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def _sensors_nozzle(cycle: int) -> dict[str, float]:
    return {"CYCLE": cycle, "DELTA_M": 0.01}


def test_over_a_virtual_bus_loss_repeat_corruption_and_wrap(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx_bus, rx_bus = bus_pair
    encoder, receiver = dbc.Encoder(), dbc.Receiver(node="FSW", deferred=frozenset())  # counters checked at once

    def exchange(msg: can.Message) -> dbc.Received:
        tx_bus.send(msg)
        got = rx_bus.recv(timeout=1.0)
        assert got is not None
        return receiver.check(got)

    frames = [encoder.message("SENSORS_NOZ", _sensors_nozzle(k)) for k in range(40)]
    statuses = [exchange(f).status for f in frames[:20]]  # counters 0..15, 0..3: wraps
    assert statuses == [dbc.FrameCheck.OK] * 20

    assert exchange(frames[19]).status is dbc.FrameCheck.REPEATED
    lost = exchange(frames[23])  # frames 20..22 never sent
    assert (lost.status, lost.lost) == (dbc.FrameCheck.LOST, 3)
    assert lost.values is not None and lost.values["CYCLE"] == 23

    corrupted = frames[24]
    corrupted.data[5] ^= 0x10
    assert exchange(corrupted).status is dbc.FrameCheck.CRC_ERROR
    assert exchange(frames[25]).status is dbc.FrameCheck.LOST  # 24 was dropped: one lost

    assert receiver.faults.lost == 3 + 1
    assert receiver.faults.counter == 3  # one repeat, two jumps
    assert receiver.faults.crc == 1


def test_counter_wraps_with_different_frames_interleaved() -> None:
    encoder, receiver = dbc.Encoder(), dbc.Receiver()
    for k in range(40):
        for name, values in [
            ("SENSORS_IMU", {"CYCLE": k, "THETA_M": 0.0, "DV_N": 0.0}),
            ("SENSORS_NOZ", _sensors_nozzle(k)),
        ]:
            assert receiver.check(encoder.message(name, values)).status is dbc.FrameCheck.OK
    assert receiver.faults == dbc.FaultCounters()


def test_all_protected_frames_detect_any_one_byte_corruption() -> None:
    for name in (n for n in dbc.frame_names() if dbc.is_protected(n)):
        good = dbc.encode(name, _zero_values(name), counter=0)
        for index, flip in itertools.product(range(8), (0x01, 0x80)):
            bad = bytearray(good)
            bad[index] ^= flip
            got = dbc.Receiver().check(dbc.can_message(name, bytes(bad)))
            assert got.status is dbc.FrameCheck.CRC_ERROR, (name, index, flip)


def _zero_values(name: str) -> dict[str, float]:
    msg = dbc.message(name)
    values: dict[str, float] = {}
    for sig in msg.signals:
        if sig.name in ("E2E_CRC", "E2E_CTR"):
            continue
        if sig.multiplexer_ids is not None and 0 not in sig.multiplexer_ids:
            continue
        lo = sig.minimum if sig.minimum is not None else 0
        hi = sig.maximum if sig.maximum is not None else 0
        values[sig.name] = min(max(0, lo), hi)
    return values
