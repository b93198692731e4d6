"""The compiled codec is cantools, bit for bit (docs/bus.md, BUS-18).

``bus_defs.codec`` compiles every frame's layout once from the DBC; cantools' ``Message.encode`` /
``decode`` (strict, scaling, ``decode_choices=False``) and ``cantools.autosar.end_to_end`` are the
reference here: over EVERY DBC message, edge values (each signal's minimum, maximum, zero, one LSB
inside, ties), random values, every multiplexer index and every E2E counter, the payload bytes and
the decoded values must be equal, and the strict checks must refuse what cantools refuses.
"""

from __future__ import annotations

import math
import random
import struct

import pytest
from cantools.autosar import end_to_end
from cantools.database.errors import EncodeError as CantoolsEncodeError

from bus_defs import dbc, e2e
from bus_defs.database import COUNTER_SIGNAL, CRC_SIGNAL

FRAMES = dbc.frame_names()


def _signals(name: str, mux_index: int | None = None):
    msg = dbc.message(name)
    sigs = [s for s in msg.signals if s.multiplexer_ids is None]
    if mux_index is not None:
        sigs += [s for s in msg.signals if s.multiplexer_ids and mux_index in s.multiplexer_ids]
    return sigs


def _mux_indices(name: str) -> list[int | None]:
    msg = dbc.message(name)
    ids = sorted({i for s in msg.signals for i in (s.multiplexer_ids or ())})
    return ids or [None]


def _edge_values(sig) -> list[float | int]:
    """Values at and near the ends of the signal's range, zero, a tie between two LSBs."""
    if sig.choices:
        return sorted(sig.choices)
    lo, hi, lsb = sig.minimum, sig.maximum, sig.scale
    if sig.is_float:
        return [v for v in (lo, hi, 0.0, -0.0, 1.5, -2.75e-3, 0.1, 3.4e38 if sig.length == 32 else 1e300)
                if lo <= v <= hi]
    vals = [lo, hi, 0, lo + lsb, hi - lsb]
    if lsb != 1:
        vals += [0.5 * lsb, -1.5 * lsb if lo < 0 else 2.5 * lsb, lo + 0.4 * lsb, hi - 0.6 * lsb,
                 hi + 0.4e-6 * lsb]  # inside cantools' 1e-6 LSB tolerance of the range check
    return [v for v in vals if lo - 1e-6 * abs(lsb) <= v <= hi + 1e-6 * abs(lsb)]


def _random_value(sig, rng: random.Random) -> float | int:
    if sig.choices:
        return rng.choice(sorted(sig.choices))
    lo, hi = sig.minimum, sig.maximum
    if sig.is_float:
        return min(max(rng.choice([rng.uniform(-1e6, 1e6), rng.uniform(-1, 1), rng.uniform(-1e30, 1e30)]), lo), hi)
    if sig.scale == 1 and sig.offset == 0:
        return rng.randint(int(lo), int(hi))
    return rng.uniform(lo, hi)


def _reference(name: str, values: dict, counter: int) -> bytes:
    """cantools' encode of ``values`` with E2E applied by cantools' profile 2 helper."""
    msg = dbc.message(name)
    data = dict(values)
    did = e2e.data_id_of(msg)
    if did is not None:
        data[CRC_SIGNAL], data[COUNTER_SIGNAL] = 0, counter % 16
    payload = msg.encode(data, strict=True)
    if did is not None:
        payload = bytes(end_to_end.apply_profile2_crc(payload, did))
    return payload


def _cases(name: str, rng: random.Random, n_random: int):
    """Signal sets of frame ``name``: every edge value of each signal with the others neutral,
    then random ones, for every multiplexer index."""
    for index in _mux_indices(name):
        sigs = [s for s in _signals(name, index) if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        neutral = {s.name: (min(s.choices) if s.choices else (0 if s.minimum <= 0 <= s.maximum else s.minimum))
                   for s in sigs}
        if index is not None:
            neutral["PARAM_INDEX"] = index
        for s in sigs:
            if s.name == "PARAM_INDEX" and index is not None:
                continue
            for v in _edge_values(s):
                yield {**neutral, s.name: v}
        for _ in range(n_random):
            vals = {s.name: _random_value(s, rng) for s in sigs}
            if index is not None:
                vals["PARAM_INDEX"] = index
            yield vals


@pytest.mark.parametrize("name", FRAMES)
def test_encode_and_decode_are_bit_identical_to_cantools_for_every_message(name: str) -> None:
    rng = random.Random(hash(name) & 0xFFFF)
    msg = dbc.message(name)
    n = 0
    for values in _cases(name, rng, 60):
        counter = rng.randrange(16)
        ours = dbc.encode(name, values, counter)
        assert ours == _reference(name, values, counter), (name, values)
        ref = msg.decode(ours, decode_choices=False)
        got = dbc.decode(name, ours)
        assert list(got) == list(ref), name  # the same signals, in cantools' order
        for k, v in ref.items():
            assert type(got[k]) is type(v) and (got[k] == v or (math.isnan(v) and math.isnan(got[k]))), (name, k)
        n += 1
    assert n > 10


@pytest.mark.parametrize("name", FRAMES)
def test_any_payload_decodes_as_cantools_decodes_it(name: str) -> None:
    rng = random.Random(7)
    msg = dbc.message(name)
    payloads = [bytes(8), b"\xff" * 8, b"\x80" * 8, b"\x7f" * 8] + [rng.randbytes(8) for _ in range(200)]
    for p in payloads:
        ref, got = msg.decode(p, decode_choices=False), dbc.decode(name, p)
        assert list(got) == list(ref)
        longer = dbc.decode(name, p + b"\x00")  # extra bytes ignored, as cantools does
        for k, v in ref.items():
            for x in (got[k], longer[k]):
                if isinstance(v, float) and math.isnan(v):
                    assert math.isnan(x)
                else:
                    assert x == v and type(x) is type(v), (name, k, p.hex())


@pytest.mark.parametrize("name", [n for n in FRAMES if dbc.is_protected(n)])
def test_every_counter_value_gives_cantools_e2e_bytes(name: str) -> None:
    values = next(_cases(name, random.Random(1), 0))
    for counter in range(40):  # wraps: only counter mod 16 is used
        assert dbc.encode(name, values, counter) == _reference(name, values, counter)


def test_the_table_driven_crc_is_cantools_profile_2_for_every_data_id() -> None:
    rng = random.Random(3)
    for data_id in range(256):
        for _ in range(8):
            p = rng.randbytes(rng.choice([2, 5, 8]))
            assert e2e.compute_crc(p, data_id) == end_to_end.compute_profile2_crc(p, data_id)
            assert e2e.verify_crc(p, data_id) == bool(end_to_end.check_profile2_crc(p, data_id))


def _refusals(name: str):
    """Bad inputs of frame ``name``: a value past each end of each ranged signal (beyond the
    tolerance), NaN and ±inf of integer signals, a missing and an unknown signal, a bad label."""
    values = next(_cases(name, random.Random(1), 0))
    sigs = {s.name: s for s in dbc.message(name).signals}
    for k in values:
        s = sigs[k]
        if s.choices or (s.is_float and s.length == 64):
            continue
        for bad, edge in ((s.minimum - s.scale, s.minimum), (s.maximum + s.scale, s.maximum)):
            if bad != edge:  # (one LSB of 1 past ±3.4e38 is the same float)
                yield {**values, k: bad}
        if not s.is_float:
            yield {**values, k: math.nan}
            yield {**values, k: math.inf}
    first = next(iter(values))
    yield {k: v for k, v in values.items() if k != first}
    yield {**values, "NOT_A_SIGNAL": 1}
    for k in values:
        if sigs[k].choices:
            yield {**values, k: "NO_SUCH_LABEL"}


@pytest.mark.parametrize("name", FRAMES)
def test_strict_encoding_refuses_what_cantools_refuses(name: str) -> None:
    msg = dbc.message(name)
    did = e2e.data_id_of(msg)
    for values in _refusals(name):
        data = dict(values)
        if did is not None:
            data[CRC_SIGNAL], data[COUNTER_SIGNAL] = 0, 0
        with pytest.raises((CantoolsEncodeError, KeyError, ValueError, OverflowError)):
            msg.encode(data, strict=True)
        with pytest.raises(dbc.EncodeError):
            dbc.encode(name, values)


def test_error_messages_name_the_frame_and_the_signal() -> None:
    good = {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": 3, "DELTA_C": 0.0}
    with pytest.raises(dbc.EncodeError, match=r'ACT_CMD: Expected signal "DELTA_C" value smaller than'):
        dbc.encode("ACT_CMD", {**good, "DELTA_C": 0.2})
    with pytest.raises(dbc.EncodeError, match=r'ACT_CMD: The signal "DELTA_C" is required'):
        dbc.encode("ACT_CMD", {k: v for k, v in good.items() if k != "DELTA_C"})
    with pytest.raises(dbc.EncodeError, match="not required to encode"):
        dbc.encode("ACT_CMD", {**good, "EXTRA": 1})
    with pytest.raises(dbc.EncodeError, match="cannot encode"):
        dbc.encode("ACT_CMD", {**good, "DELTA_C": math.nan})
    with pytest.raises(dbc.EncodeError, match="value table"):
        dbc.encode("ACT_CMD", {**good, "FSW_MODE": 3})


def test_non_strict_encoding_lets_forged_frames_through_like_cantools() -> None:
    """Test drivers forge frames with ``strict=False`` (e.g. ±inf parameters, an unlisted enum)."""
    msg = dbc.message("PARAM_SET")
    values = {"PARAM_TXN": 1, "PARAM_INDEX": 4, "TAU_EST": math.inf}
    ours = dbc.encode("PARAM_SET", values, 5, strict=False)
    ref = msg.encode({**values, CRC_SIGNAL: 0, COUNTER_SIGNAL: 5}, strict=False)
    assert ours == bytes(end_to_end.apply_profile2_crc(ref, e2e.data_id_of(msg)))
    assert struct.unpack_from("<f", ours, 4)[0] == math.inf
    with pytest.raises(dbc.EncodeError):  # a raw value too wide is still refused
        dbc.encode("ACT_CMD", {"FSW_MODE": 1, "MAG_LIM": 0, "BUCKET_LIM": 0, "CYCLE_ECHO": 1 << 16,
                               "DELTA_C": 0.0}, strict=False)


def test_the_conversion_kind_is_cantools_own_for_every_signal_and_converts_as_cantools_does() -> None:
    """The codec's one dependency on how cantools converts (codec.conversion_kind, public API only):
    for a plain signal the kind is the class cantools built; for every signal, value table or not,
    the raw value of its edge values is cantools' own ``numeric_scaled_to_raw``. A cantools release
    that changes either fails here, not on the bus."""
    from cantools.database.conversion import IdentityConversion, LinearIntegerConversion

    from bus_defs.codec import _IDENTITY, _LINEAR, _LINEAR_INT, _Sig, conversion_kind

    checked = 0
    for name in dbc.frame_names():
        for mux in _mux_indices(name):
            for sig in _signals(name, mux):
                conv = sig.conversion
                kind = conversion_kind(conv.scale, conv.offset, bool(sig.is_float))
                if not sig.choices:
                    want = (_IDENTITY if isinstance(conv, IdentityConversion)
                            else _LINEAR_INT if isinstance(conv, LinearIntegerConversion) else _LINEAR)
                    assert kind == want, f"{name}.{sig.name}"
                compiled = _Sig(sig)
                for v in _edge_values(sig):
                    assert compiled.to_raw(v) == conv.numeric_scaled_to_raw(v), f"{name}.{sig.name} = {v!r}"
                checked += 1
    assert checked > 100
