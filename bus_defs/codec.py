"""Encoding and decoding frames by name: the wire formats of ``boost_sil.dbc``, with E2E applied.

One rounding rule everywhere: a scaled value goes to the nearest LSB, ties to even (Python's
:func:`round`, as cantools' encoder does; :func:`wire_value` reproduces it with ``numpy.rint``).
Encoding is strict: a missing signal, a value outside the DBC ``[min|max]`` or a number an
enumeration does not list raises :class:`EncodeError`. Enumerations decode to their integer (encoding accepts the label too).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable, Mapping
from typing import Any

import can
import numpy as np
from cantools.database.can import Message, Signal
from cantools.database.errors import DecodeError
from cantools.database.errors import EncodeError as CantoolsEncodeError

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


def _saturated(msg: Message, values: Mapping[str, object]) -> dict[str, object]:
    out = dict(values)
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        sig: Signal = msg.get_signal_by_name(name)
        if sig.minimum is not None and value < sig.minimum:
            out[name] = sig.minimum
        elif sig.maximum is not None and value > sig.maximum:
            out[name] = sig.maximum
    return out


def _check_enums(name: str, enums: Mapping[str, frozenset[int]], data: Mapping[str, object]) -> None:
    """A number given for an enumeration must be one its value table lists (labels cantools checks)."""
    for sig, allowed in enums.items():
        value = data.get(sig)
        if isinstance(value, int | float) and not isinstance(value, bool) and value not in allowed:
            raise EncodeError(f"{name}: {sig} = {value!r} is not in its value table {sorted(allowed)}")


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
    frame = frame_info(name)
    msg = frame.message
    data: dict[str, object] = dict(values)
    if frame.data_id is not None:
        for reserved in (CRC_SIGNAL, COUNTER_SIGNAL):
            if reserved in data:
                raise EncodeError(f"{name}: {reserved} is set by encode(), do not pass it")
        data[CRC_SIGNAL] = 0
        data[COUNTER_SIGNAL] = counter % e2e.COUNTER_MODULO
    if saturate:
        data = _saturated(msg, data)
    if strict:
        _check_enums(name, frame.enums, data)
    try:
        payload = msg.encode(data, strict=strict)  # type: ignore[arg-type]
    except CantoolsEncodeError as exc:
        raise EncodeError(f"{name}: {exc}") from None
    except (ValueError, OverflowError, TypeError, KeyError) as exc:
        raise EncodeError(f"{name}: cannot encode {dict(values)!r}: {exc}") from exc
    if frame.data_id is not None:
        payload = e2e.protect(payload, frame.data_id, counter)
    return payload


def can_message(name: str, payload: bytes) -> can.Message:
    """Wrap an encoded payload of frame ``name`` into a classic, standard-identifier CAN frame."""
    return can.Message(arbitration_id=frame_id(name), data=payload, is_extended_id=False)


def decode(name: str, payload: bytes) -> dict[str, Value]:
    """Decode the payload of frame ``name`` without any check (enumerations as integers)."""
    decoded = frame_info(name).message.decode(payload, decode_choices=False)
    return dict(decoded)  # type: ignore[arg-type]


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
