"""Encoding and decoding frames by name: the wire formats of ``boost_sil.dbc``, with E2E applied.

The one codec of the bus: each frame's layout is compiled once from the DBC (shifts and masks on
one integer, table-driven E2E CRC), bit-identical to cantools' ``Message.encode``/``decode``, which
stays the reference in tests/test_codec.py (docs/bus.md, BUS-18).

One rounding rule everywhere: a scaled value goes to the nearest LSB, ties to even (Python's
:func:`round`, as cantools' encoder does; :func:`wire_value` reproduces it with ``numpy.rint``).
Encoding is strict: a missing signal, a value outside the DBC ``[min|max]`` or a number an
enumeration does not list raises :class:`EncodeError`. Enumerations decode to their integer (encoding
accepts the label too).
"""

from __future__ import annotations

import functools
import struct
import zlib
from collections.abc import Iterable, Mapping
from typing import Any

import can
import numpy as np
from cantools.database.can import Signal
from cantools.database.conversion import BaseConversion, IdentityConversion, LinearIntegerConversion
from cantools.database.errors import DecodeError

from bus_defs import e2e
from bus_defs.database import COUNTER_SIGNAL, CRC_SIGNAL, frame_id, frame_info, signal
from bus_defs.errors import EncodeError

__all__ = [
    "DecodeError",
    "EncodeError",
    "Encoder",
    "Value",
    "can_message",
    "decode",
    "encode",
    "param_table_crc",
    "payload_crc32",
    "wire_value",
]

Value = int | float


def wire_value(frame: str, signal_name: str, value: Any) -> Any:
    """What the wire makes of a physical value: clamped to the DBC ``[min|max]`` (as
    ``encode(..., saturate=True)``), then rounded to the nearest LSB, ties to even (as cantools'
    encoder), then scaled back (as the decoder). Works elementwise on numpy arrays.

    ``decode(encode(v, saturate=True))`` equals ``wire_value(v)`` bit for bit for every finite value
    of a linear signal without offset; the in-process "wire" evaluator uses this to reproduce the bus.
    """
    sig: Signal = signal(frame, signal_name)
    if sig.offset != 0:
        raise ValueError(f"{frame}.{signal_name}: wire_value supports signals without offset only")
    lsb = float(sig.scale)
    clipped = np.clip(value, sig.minimum, sig.maximum)
    return np.rint(clipped / lsb) * lsb


# ------------------------------------------------------------------------------------ the compiled codec
#
# Each frame's layout is compiled once from the DBC (cantools' Message): per signal its start bit,
# width, mask, sign, wire type and the conversion constants cantools uses. Encoding ORs each raw
# value into one integer that becomes the 8 bytes (Intel byte order: bit k of the frame is bit k of
# ``int.from_bytes(payload, "little")``); decoding shifts and masks it back. The arithmetic and the
# checks are cantools' own (``Message.encode``/``decode`` of cantools 45: the conversions' formulas,
# the range check's 1e-6 LSB tolerance, the multiplexer's selection), so the bytes and values are
# identical: tests/test_codec.py holds this against cantools over every message.

_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_IDENTITY, _LINEAR_INT, _LINEAR = 0, 1, 2


def conversion_kind(scale: float, offset: float, is_float: bool) -> int:
    """Which of cantools' numeric conversions a signal's raw value goes through (``_IDENTITY``,
    ``_LINEAR_INT`` or ``_LINEAR``), asked of cantools' public factory: a signal with a value table
    converts its numbers as the factory's choice for the same scale and offset does. The one place
    the codec depends on how cantools converts (tests/test_codec.py holds it over every signal and
    fails on a cantools release that changes the rule)."""
    numeric = BaseConversion.factory(scale=scale, offset=offset, choices=None, is_float=is_float)
    if isinstance(numeric, IdentityConversion):
        return _IDENTITY
    if isinstance(numeric, LinearIntegerConversion):
        return _LINEAR_INT
    return _LINEAR


class _Sig:
    """One signal's compiled layout and conversion."""

    __slots__ = ("bits", "conv", "float_bits", "hi", "labels", "length", "lo", "mask", "maximum", "minimum",
                 "name", "offset", "raw_choices", "scale", "sign_bit", "simple", "start")

    def __init__(self, sig: Signal) -> None:
        if sig.byte_order != "little_endian":
            raise ValueError(f"{sig.name}: the compiled codec knows Intel (little-endian) signals only")
        conv = sig.conversion
        self.name, self.start, self.length = sig.name, int(sig.start), int(sig.length)
        self.mask = (1 << self.length) - 1
        self.sign_bit = 1 << (self.length - 1) if sig.is_signed and not sig.is_float else 0
        self.float_bits = self.length if sig.is_float else 0
        if self.float_bits not in (0, 32, 64):
            raise ValueError(f"{sig.name}: a float signal is 32 or 64 bits")
        self.scale, self.offset = conv.scale, conv.offset
        self.conv = conversion_kind(conv.scale, conv.offset, bool(sig.is_float))
        self.minimum, self.maximum = sig.minimum, sig.maximum
        tol = abs(conv.scale) * 1e-6  # cantools' tolerance of the range check
        self.lo = None if sig.minimum is None else sig.minimum - tol
        self.hi = None if sig.maximum is None else sig.maximum + tol
        self.raw_choices = frozenset(sig.choices) if sig.choices else frozenset()
        self.labels = {str(text): int(n) for n, text in sig.choices.items()} if sig.choices else {}
        #: an integer field of a plain number, no value table: the one-call path of number_bits()
        self.simple = not self.raw_choices and not self.float_bits and self.conv != _LINEAR_INT

    def to_raw(self, value: Any) -> int | float:
        """The raw value of a physical number or a label (cantools' ``numeric_scaled_to_raw``)."""
        if isinstance(value, str):
            return self.labels[value]
        if self.conv == _IDENTITY:
            return value if self.float_bits else round(value)
        if self.conv == _LINEAR_INT:
            raw = value - self.offset
            quotient, remainder = divmod(raw, self.scale)
            return round(quotient if remainder == 0 else raw / self.scale)
        raw = (value - self.offset) / self.scale
        return raw if self.float_bits else round(raw)

    def checked_raw(self, frame: str, value: Any) -> int | float:
        """cantools' strict check of one value, and its raw value: a label must exist; a number's
        raw value is computed first (NaN or ±inf of an integer signal cannot be), then it must be
        within the DBC range unless its raw value is listed in the value table."""
        if isinstance(value, str):
            if value not in self.labels:
                raise EncodeError(f'{frame}: Invalid value specified for signal "{self.name}": "{value}"')
            return self.labels[value]
        if self.raw_choices and not isinstance(value, bool) and value not in self.raw_choices:
            # stricter than cantools (which range-checks an unlisted number): an enumeration's
            # number must be listed
            raise EncodeError(f"{frame}: {self.name} = {value!r} is not in its value table {sorted(self.raw_choices)}")
        raw = self.to_raw(value)
        if self.raw_choices and raw in self.raw_choices:
            return raw
        self.check_range(frame, value)
        return raw

    def check_range(self, frame: str, value: float) -> None:
        """cantools' range check of a number (with its tolerance), with cantools' message."""
        if self.lo is not None and value < self.lo:
            raise EncodeError(f'{frame}: Expected signal "{self.name}" value greater than or equal to '
                              f'{self.minimum} in message "{frame}", but got {value}.')
        if self.hi is not None and value > self.hi:
            raise EncodeError(f'{frame}: Expected signal "{self.name}" value smaller than or equal to '
                              f'{self.maximum} in message "{frame}", but got {value}.')

    def number_bits(self, frame: str, value: float, strict: bool, saturate: bool) -> int:
        """:meth:`checked_raw` (or :meth:`to_raw`) then :meth:`pack`, in one call, for a ``simple``
        signal and a value of type ``int`` or ``float`` (the per-cycle case); the same results."""
        if saturate:
            if self.minimum is not None and value < self.minimum:
                value = self.minimum
            elif self.maximum is not None and value > self.maximum:
                value = self.maximum
        raw = round(value if self.conv == _IDENTITY else (value - self.offset) / self.scale)
        if strict:
            self.check_range(frame, value)
        if self.sign_bit:
            if not -self.sign_bit <= raw < self.sign_bit:
                raise OverflowError(f'"{self.name}" does not fit in {self.length} signed bits: {raw}')
        elif not 0 <= raw <= self.mask:
            raise OverflowError(f'"{self.name}" does not fit in {self.length} unsigned bits: {raw}')
        return (raw & self.mask) << self.start

    def pack(self, raw: int | float) -> int:
        """The raw value's bits, in place in the frame's integer."""
        if self.float_bits == 32:
            raw = int.from_bytes(_F32.pack(raw), "little")
        elif self.float_bits == 64:
            raw = int.from_bytes(_F64.pack(raw), "little")
        elif self.sign_bit:
            if not -self.sign_bit <= raw < self.sign_bit:
                raise OverflowError(f'"{self.name}" does not fit in {self.length} signed bits: {raw}')
        elif not 0 <= raw <= self.mask:
            raise OverflowError(f'"{self.name}" does not fit in {self.length} unsigned bits: {raw}')
        return (raw & self.mask) << self.start

    def unpack(self, x: int) -> int | float:
        """The physical value of this signal in the frame's integer ``x`` (enumerations as numbers)."""
        raw = (x >> self.start) & self.mask
        if self.float_bits == 32:
            raw = _F32.unpack(raw.to_bytes(4, "little"))[0]
        elif self.float_bits == 64:
            raw = _F64.unpack(raw.to_bytes(8, "little"))[0]
        elif raw & self.sign_bit:
            raw -= self.sign_bit << 1
        if self.conv == _IDENTITY:
            return raw
        return raw * self.scale + self.offset


class _FrameCodec:
    """One frame compiled: its plain signals, its multiplexer (if any), length and E2E data ID."""

    __slots__ = ("by_name", "ctr", "data_id", "length", "mux", "mux_name", "name", "plain", "user", "user_names")

    def __init__(self, name: str) -> None:
        frame = frame_info(name)
        msg = frame.message
        self.name, self.data_id, self.length = name, frame.data_id, int(msg.length)
        self.by_name = {s.name: _Sig(s) for s in msg.signals}
        self.plain = tuple(self.by_name[s.name] for s in msg.signals if s.multiplexer_ids is None)
        # a protected frame's E2E fields are the codec's (CRC 0 then computed, counter given)
        e2e_fields = (CRC_SIGNAL, COUNTER_SIGNAL) if self.data_id is not None else ()
        self.user = tuple(s for s in self.plain if s.name not in e2e_fields)
        self.ctr = self.by_name[COUNTER_SIGNAL] if self.data_id is not None else None
        self.user_names = frozenset(s.name for s in self.user)
        muxers = {s.multiplexer_signal for s in msg.signals if s.multiplexer_ids is not None}
        if len(muxers) > 1:
            raise ValueError(f"{name}: the compiled codec knows one multiplexer per frame")
        self.mux_name = muxers.pop() if muxers else None
        self.mux: dict[int, tuple[_Sig, ...]] = {}
        for s in msg.signals:
            for index in s.multiplexer_ids or ():
                self.mux.setdefault(int(index), ())
                self.mux[int(index)] += (self.by_name[s.name],)

    def _mux_number(self, value: Any) -> int:
        sel = self.by_name[self.mux_name]  # type: ignore[index]
        if isinstance(value, str):
            if value not in sel.labels:
                raise EncodeError(f"{self.name}: unknown label {value!r} of {self.mux_name}")
            return sel.labels[value]
        return int(value)

    def used(self, data: Mapping[str, Any]) -> tuple[_Sig, ...]:
        """The signals that encode ``data`` (cantools' ``gather_signals``, the E2E fields of a
        protected frame left out): the plain ones and those of the multiplexer value given."""
        if self.mux_name is None and data.keys() == self.user_names and None not in data.values():
            return self.user
        for sig in self.user:
            if data.get(sig.name) is None:
                raise EncodeError(f'{self.name}: The signal "{sig.name}" is required for encoding.')
        if self.mux_name is None:
            return self.user
        number = self._mux_number(data[self.mux_name])
        chosen = self.mux.get(number)
        if chosen is None:
            raise EncodeError(f'{self.name}: A valid value for the multiplexer selector signal "{self.mux_name}" '
                              f"is required: got {data[self.mux_name]}")
        for sig in chosen:
            if data.get(sig.name) is None:
                raise EncodeError(f'{self.name}: The signal "{sig.name}" is required for encoding.')
        return self.user + chosen

    def encode(self, data: Mapping[str, Any], counter: int, strict: bool, saturate: bool) -> bytes:
        """The payload of ``data``, E2E applied (see :func:`encode`): one pass over the signals —
        clamp (``saturate``), check (``strict``), convert, shift into place."""
        if self.ctr is not None and (CRC_SIGNAL in data or COUNTER_SIGNAL in data):
            reserved = CRC_SIGNAL if CRC_SIGNAL in data else COUNTER_SIGNAL
            raise EncodeError(f"{self.name}: {reserved} is set by encode(), do not pass it")
        if strict:
            sigs = self.used(data)
            if len(data) != len(sigs):
                extra = set(data) - {s.name for s in sigs}
                raise EncodeError(f"{self.name}: The following signals were specified but are not required "
                                  f"to encode the message:{extra}")
        else:
            sigs = self._all_given(data)
        x = 0 if self.ctr is None else (counter % e2e.COUNTER_MODULO) << self.ctr.start
        for sig in sigs:
            value = data[sig.name]
            kind = type(value)
            if sig.simple and (kind is float or kind is int):
                x |= sig.number_bits(self.name, value, strict, saturate)
                continue
            if saturate and (kind is float or kind is int):  # never labels or bools (NaN: no comparison holds)
                if sig.minimum is not None and value < sig.minimum:
                    value = sig.minimum
                elif sig.maximum is not None and value > sig.maximum:
                    value = sig.maximum
            x |= sig.pack(sig.checked_raw(self.name, value) if strict else sig.to_raw(value))
        payload = x.to_bytes(self.length, "little")
        if self.data_id is None:
            return payload
        return bytes((e2e.compute_crc(payload, self.data_id),)) + payload[1:]

    def _all_given(self, data: Mapping[str, Any]) -> tuple[_Sig, ...]:
        """Non-strict: the signals to encode, a missing one an error (cantools raises KeyError)."""
        plain = self.user
        if self.mux_name is not None:
            number = self._mux_number(data[self.mux_name])
            if number not in self.mux:
                raise EncodeError(f"{self.name}: Expected multiplexer id in {sorted(self.mux)}, for multiplexer "
                                  f'"{self.mux_name}" but got {number}')
            plain = plain + self.mux[number]
        for sig in plain:
            if sig.name not in data:
                raise KeyError(sig.name)
        return plain

    def decode(self, payload: bytes) -> dict[str, Value]:
        if len(payload) < self.length:
            raise DecodeError(f"Wrong data size: {len(payload)} instead of {self.length} bytes")
        x = int.from_bytes(payload[:self.length], "little")
        out = {sig.name: sig.unpack(x) for sig in self.plain}
        if self.mux_name is not None:
            chosen = self.mux.get(int(out[self.mux_name]))
            if chosen is None:
                raise DecodeError(f"{self.name}: no signals for {self.mux_name} = {out[self.mux_name]}")
            for sig in chosen:
                out[sig.name] = sig.unpack(x)
        return out  # type: ignore[return-value]


@functools.cache
def _codec(name: str) -> _FrameCodec:
    """The compiled codec of frame ``name`` (a ``KeyError`` naming the frames for another name)."""
    return _FrameCodec(name)


def encode(
    name: str,
    values: Mapping[str, object],
    counter: int = 0,
    *,
    strict: bool = True,
    saturate: bool = False,
) -> bytes:
    """Encode frame ``name`` into its 8 data bytes, with the E2E counter and CRC applied.

    :param name: the frame name.
    :param values: every signal of the frame except ``E2E_CRC``/``E2E_CTR`` (filled in here);
        physical values, or labels for enumerations.
    :param counter: the E2E sequence counter (modulo 16); ignored for unprotected frames.
    :param strict: check that exactly the frame's signals are given, within ``[min|max]`` and, for
        enumerations, listed in the value table.
        Only test drivers that forge bad frames turn this off.
    :param saturate: clamp out-of-range numbers to ``[min|max]`` first (for telemetry that may
        legitimately leave its range, e.g. truth of a diverging run). NaN is never clamped.
    :raises EncodeError: a signal is missing, unknown, NaN or out of range.
    """
    codec = _codec(name)
    try:
        return codec.encode(values, counter, strict, saturate)
    except EncodeError:
        raise
    except (ValueError, OverflowError, TypeError, KeyError, AttributeError, struct.error) as exc:
        raise EncodeError(f"{name}: cannot encode {dict(values)!r}: {exc}") from exc


def can_message(name: str, payload: bytes) -> can.Message:
    """Wrap an encoded payload of frame ``name`` into a classic, standard-identifier CAN frame."""
    return can.Message(arbitration_id=frame_id(name), data=payload, is_extended_id=False)


def decode(name: str, payload: bytes) -> dict[str, Value]:
    """Decode the payload of frame ``name`` without any check (enumerations as integers).

    :raises DecodeError: fewer bytes than the frame has (extra bytes are ignored, as cantools does).
    """
    return _codec(name).decode(bytes(payload))


class Encoder:
    """Sender side: encodes frames by name and keeps one free-running E2E counter per frame.

    Counters start at 0, advance only when a frame was encoded, and are never reset by a run
    reset: receivers see an unbroken sequence for the life of the sending process.
    """

    def __init__(self) -> None:
        self._counters: dict[str, int] = {}

    def next_counter(self, name: str) -> int:
        """Take the next counter value of frame ``name`` (for a frame encoded elsewhere, e.g. a test
        driver's deliberately bad one, that must keep the sender's one sequence)."""
        counter = self._counters.get(name, 0)
        self._counters[name] = (counter + 1) % e2e.COUNTER_MODULO
        return counter

    def encode(self, name: str, values: Mapping[str, object], *, saturate: bool = False) -> bytes:
        """Encode frame ``name`` with its next counter value (see :func:`encode`)."""
        counter = self._counters.get(name, 0)
        payload = encode(name, values, counter, saturate=saturate)
        self._counters[name] = (counter + 1) % e2e.COUNTER_MODULO
        return payload

    def message(self, name: str, values: Mapping[str, object], *, saturate: bool = False) -> can.Message:
        """Encode frame ``name`` and wrap it as a :class:`can.Message` ready for ``bus.send``."""
        return can_message(name, self.encode(name, values, saturate=saturate))


def payload_crc32(payload: bytes) -> int:
    """CRC-32/ISO-HDLC (``zlib.crc32``: reflected polynomial 0x04C11DB7, initial value and final
    XOR 0xFFFFFFFF) of ``payload``: the check value one frame carries for another's bytes."""
    return zlib.crc32(bytes(payload)) & 0xFFFFFFFF


def param_table_crc(values: Iterable[float]) -> int:
    """CRC-32 of a parameter table as it travels on the bus.

    :func:`payload_crc32` over the concatenation, in index order 0, 1, …, count−1, of each value's
    IEEE-754 binary32 little-endian bytes — exactly bytes 4..7 of its ``PARAM_SET`` frame. Values
    are rounded to binary32 first, as the wire does; NaN payloads are hashed as given.

    :raises OverflowError: a finite value too large for binary32.
    """
    return payload_crc32(b"".join(struct.pack("<f", float(v)) for v in values))
