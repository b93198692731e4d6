"""The bus contract: the DBC file loaded once with cantools, and frames encoded/checked by name.

Other packages never write a frame identifier, bit position or scaling: they name a frame and its
signals (as written in ``boost_sil.dbc``) and call this module.

Sending::

    tx = Encoder()                        # keeps one E2E counter per frame
    bus.send(tx.message("ACT_CMD", {"FSW_MODE": "RUN", "MAG_LIM": 0, "BUCKET_LIM": 0,
                                    "CYCLE_ECHO": k, "DELTA_C": delta_c}))

Receiving::

    rx = Receiver(node="PLANT")           # checks identifier, length, CRC and counter; counts faults
    got = rx.check(bus.recv())
    if got.accepted and got.name == "ACT_CMD": ...
    sensors = CycleAssembler("SENSORS")   # a cycle's frames, complete
    if (cycle_set := sensors.add(got)) is not None: ...

Values are plain numbers: enumerations decode to their integer (:func:`enum_value` gives the
integer of a label; encoding accepts the label string too). Encoding is strict: a missing signal or a
value outside the DBC ``[min|max]`` raises :class:`EncodeError`. Scaled values are rounded to the
nearest LSB with ties to even (Python's :func:`round`, as cantools does); every receiver and the
tests rely on that rule.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import can
import cantools
import numpy as np
from cantools.database.can import Database, Message, Signal
from cantools.database.errors import DecodeError, EncodeError

from bus_defs import e2e

__all__ = [
    "DBC_PATH",
    "CycleAssembler",
    "CycleSet",
    "DecodeError",
    "EncodeError",
    "Encoder",
    "FaultCounters",
    "FrameCheck",
    "Received",
    "Receiver",
    "bus_load",
    "can_message",
    "cycle_set_frames",
    "cycle_time",
    "decode",
    "encode",
    "enum_label",
    "enum_value",
    "frame_id",
    "frame_loads",
    "frame_name",
    "float64_from_words",
    "float64_words",
    "frame_names",
    "is_protected",
    "load_db",
    "message",
    "param_signal",
    "param_table_crc",
    "signal_lsb",
    "wire_value",
    "worst_case_frame_bits",
]

#: The DBC file (package data); give it to ``cantools decode``/``cantools dump`` on the command line.
DBC_PATH: Final = Path(__file__).with_name("boost_sil.dbc")

_CRC_SIGNAL: Final = "E2E_CRC"
_COUNTER_SIGNAL: Final = "E2E_CTR"
_CYCLE_SIGNAL: Final = "CYCLE"
_CYCLE_TAG_SIGNAL: Final = "CYCLE_TAG"
_CYCLE_SET_ATTRIBUTE: Final = "CycleSet"
_PARAM_FRAME: Final = "PARAM_SET"
_PARAM_VALUE_PREFIX: Final = "VALUE_"
_FRAME_LENGTH: Final = 8
_TAG_MASK: Final = 0x0F
_COUNTER_SATURATION: Final = 255

Value = int | float


# ------------------------------------------------------------------------------------ loading


@functools.cache
def load_db() -> Database:
    """Load ``boost_sil.dbc`` once (strict: overlapping or oversized signals are an error)."""
    db = cantools.database.load_file(DBC_PATH, database_format="dbc", strict=True)
    if not isinstance(db, Database):  # pragma: no cover - a DBC always loads as a CAN database
        raise TypeError(f"{DBC_PATH} did not load as a CAN database")
    return db


@dataclass(frozen=True, slots=True)
class _Frame:
    """What this module needs to know about one frame, computed once."""

    message: Message
    data_id: int | None
    signals: frozenset[str]


@functools.cache
def _frames() -> dict[str, _Frame]:
    frames: dict[str, _Frame] = {}
    for msg in load_db().messages:
        frames[msg.name] = _Frame(msg, e2e.data_id_of(msg), frozenset(s.name for s in msg.signals))
    return frames


@functools.cache
def _names_by_id() -> dict[int, str]:
    return {f.message.frame_id: name for name, f in _frames().items()}


def _frame(name: str) -> _Frame:
    try:
        return _frames()[name]
    except KeyError:
        raise KeyError(f"no frame {name!r} in {DBC_PATH.name}; frames: {', '.join(_frames())}") from None


def frame_names() -> tuple[str, ...]:
    """All frame names, in identifier (priority) order."""
    return tuple(sorted(_frames(), key=lambda n: _frames()[n].message.frame_id))


def message(name: str) -> Message:
    """The cantools message of frame ``name`` (for signal metadata: units, ranges, comments)."""
    return _frame(name).message


def frame_id(name: str) -> int:
    """The 11-bit identifier of frame ``name``."""
    return int(_frame(name).message.frame_id)


def frame_name(identifier: int) -> str:
    """The name of the frame with ``identifier``.

    :raises KeyError: for an identifier not in the DBC.
    """
    try:
        return _names_by_id()[identifier]
    except KeyError:
        raise KeyError(f"no frame with identifier 0x{identifier:03X} in {DBC_PATH.name}") from None


def cycle_time(name: str) -> float | None:
    """The cycle time of frame ``name`` in seconds (DBC ``GenMsgCycleTime``), ``None`` if on demand."""
    ms = _frame(name).message.cycle_time
    return None if ms is None else ms / 1000.0


def is_protected(name: str) -> bool:
    """Whether frame ``name`` carries the E2E CRC and counter (it has an ``E2EDataID``)."""
    return _frame(name).data_id is not None


def enum_value(frame: str, signal: str, label: str) -> int:
    """The integer of ``label`` in the value table of ``signal`` in ``frame``."""
    sig = _frame(frame).message.get_signal_by_name(signal)
    for number, text in (sig.choices or {}).items():
        if str(text) == label:
            return int(number)
    raise KeyError(f"{frame}.{signal} has no value {label!r}")


def enum_label(frame: str, signal: str, value: int) -> str:
    """The label of integer ``value`` in the value table of ``signal`` in ``frame``."""
    choices = _frame(frame).message.get_signal_by_name(signal).choices
    if choices is None or value not in choices:
        raise KeyError(f"{frame}.{signal} has no value {value}")
    return str(choices[value])


def signal_lsb(frame: str, signal: str) -> float:
    """The LSB (DBC scale) of ``signal`` in ``frame``: the resolution of its wire format."""
    return float(_frame(frame).message.get_signal_by_name(signal).scale)


def wire_value(frame: str, signal: str, value: Any) -> Any:
    """What the wire makes of a physical value: clamped to the DBC ``[min|max]`` (as
    ``encode(..., saturate=True)``), then rounded to the nearest LSB, ties to even (as cantools'
    encoder), then scaled back (as the decoder). Works elementwise on numpy arrays.

    ``decode(encode(v, saturate=True))`` equals ``wire_value(v)`` bit for bit for every finite value
    of a linear signal without offset; the in-process "wire" evaluator uses this to reproduce the bus.
    """
    sig: Signal = _frame(frame).message.get_signal_by_name(signal)
    if sig.offset != 0:
        raise ValueError(f"{frame}.{signal}: wire_value supports signals without offset only")
    lsb = float(sig.scale)
    clipped = np.clip(value, sig.minimum, sig.maximum)
    return np.rint(clipped / lsb) * lsb


def float64_words(value: float) -> tuple[int, int]:
    """A binary64 value as its (upper, lower) 32-bit halves, for two 32-bit unsigned signals."""
    (bits,) = struct.unpack("<Q", struct.pack("<d", float(value)))
    return bits >> 32, bits & 0xFFFFFFFF


def float64_from_words(upper: int, lower: int) -> float:
    """The binary64 value whose bits are ``upper`` (63..32) and ``lower`` (31..0); exact inverse of
    :func:`float64_words`."""
    (value,) = struct.unpack("<d", struct.pack("<Q", (int(upper) << 32) | int(lower)))
    return float(value)


# ------------------------------------------------------------------------------------ encoding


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
    :param strict: check that exactly the frame's signals are given and within ``[min|max]``.
        Only test drivers that forge bad frames turn this off.
    :param saturate: clamp out-of-range numbers to ``[min|max]`` first (for telemetry that may
        legitimately leave its range, e.g. truth of a diverging run). NaN is never clamped.
    :raises EncodeError: a signal is missing, unknown, NaN or out of range.
    """
    frame = _frame(name)
    msg = frame.message
    data: dict[str, object] = dict(values)
    if frame.data_id is not None:
        for reserved in (_CRC_SIGNAL, _COUNTER_SIGNAL):
            if reserved in data:
                raise EncodeError(f"{name}: {reserved} is set by encode(), do not pass it")
        data[_CRC_SIGNAL] = 0
        data[_COUNTER_SIGNAL] = counter % e2e.COUNTER_MODULO
    if saturate:
        data = _saturated(msg, data)
    try:
        payload = msg.encode(data, strict=strict)  # type: ignore[arg-type]
    except EncodeError as exc:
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
    decoded = _frame(name).message.decode(payload, decode_choices=False)
    return dict(decoded)  # type: ignore[arg-type]


class Encoder:
    """Sender side: encodes frames by name and keeps one free-running E2E counter per frame.

    Counters start at 0, advance only when a frame was encoded, and are never reset by a run
    reset: receivers see an unbroken sequence for the life of the sending process.
    """

    def __init__(self) -> None:
        self._counters: dict[str, int] = {}

    def encode(self, name: str, values: Mapping[str, object], *, saturate: bool = False) -> bytes:
        """Encode frame ``name`` with its next counter value (see :func:`encode`)."""
        counter = self._counters.get(name, 0)
        payload = encode(name, values, counter, saturate=saturate)
        self._counters[name] = (counter + 1) % e2e.COUNTER_MODULO
        return payload

    def message(self, name: str, values: Mapping[str, object], *, saturate: bool = False) -> can.Message:
        """Encode frame ``name`` and wrap it as a :class:`can.Message` ready for ``bus.send``."""
        return can_message(name, self.encode(name, values, saturate=saturate))


# ------------------------------------------------------------------------------------ receiving


class FrameCheck(enum.Enum):
    """What :meth:`Receiver.check` found in one received CAN frame."""

    #: Known frame, length 8, CRC good, counter = previous + 1 (or first seen).
    OK = "ok"
    #: As OK but the counter jumped by n ≥ 2: ``lost`` = n − 1 frames missing; the data is fresh.
    LOST = "lost"
    #: CRC good but the same counter as the previous frame: a stale repeat; do not use the data.
    REPEATED = "repeated"
    #: E2E CRC mismatch: corrupted or masqueraded; no data.
    CRC_ERROR = "crc_error"
    #: Known identifier but not 8 data bytes (also: remote or CAN FD frame); no data.
    WRONG_DLC = "wrong_dlc"
    #: Identifier not in the DBC, or an extended (29-bit) identifier; no data.
    UNKNOWN_ID = "unknown_id"
    #: A known frame this node does not receive, or a CAN error frame: not checked, not counted.
    IGNORED = "ignored"


@dataclass(frozen=True, slots=True)
class Received:
    """One received frame after checking.

    :ivar status: the check result.
    :ivar frame_id: the CAN identifier as received.
    :ivar name: the frame name (``None`` for an unknown identifier).
    :ivar values: decoded signals (``None`` when there is no trustworthy data); for
        :attr:`FrameCheck.REPEATED` the repeated content is given for logging only.
    :ivar lost: frames missing before this one.
    :ivar timestamp: the receive timestamp of the CAN frame (python-can, seconds).
    """

    status: FrameCheck
    frame_id: int
    name: str | None = None
    values: Mapping[str, Value] | None = None
    lost: int = 0
    timestamp: float = 0.0

    @property
    def accepted(self) -> bool:
        """Whether the frame's values may be used (status OK or LOST)."""
        return self.status in (FrameCheck.OK, FrameCheck.LOST)


@dataclass(slots=True)
class FaultCounters:
    """Receive-side fault counters of one node (unbounded here; saturated to 8 bits on the wire).

    ``stale`` is the node's to count (only it knows its timeouts); the others are counted by
    :class:`Receiver`.
    """

    lost: int = 0
    stale: int = 0
    crc: int = 0
    counter: int = 0
    unknown_id: int = 0
    wrong_dlc: int = 0

    def as_signals(self) -> dict[str, int]:
        """The counters as the signals of a ``FAULTS_<node>`` frame, saturated at 255."""
        raw = {
            "LOST": self.lost,
            "STALE": self.stale,
            "CRC_ERR": self.crc,
            "CTR_ERR": self.counter,
            "UNKNOWN_ID": self.unknown_id,
            "WRONG_DLC": self.wrong_dlc,
        }
        return {k: min(v, _COUNTER_SATURATION) for k, v in raw.items()}


class Receiver:
    """Receiver side: classify every received CAN frame and count faults.

    :param node: the DBC node this receiver belongs to (``PLANT``, ``FSW``, ``TUNER``,
        ``RECORDER``); frames not addressed to it are :attr:`FrameCheck.IGNORED`. ``None``
        checks every frame.
    """

    def __init__(self, node: str | None = None) -> None:
        nodes = {n.name for n in load_db().nodes}
        if node is not None and node not in nodes:
            raise ValueError(f"unknown node {node!r}; nodes: {', '.join(sorted(nodes))}")
        self.node = node
        self.faults = FaultCounters()
        self._checker = e2e.CounterChecker()

    def check(self, msg: can.Message) -> Received:
        """Check one frame from ``bus.recv()``; never raises for bad input."""
        fid = int(msg.arbitration_id)
        stamp = float(msg.timestamp)
        if msg.is_error_frame:
            return Received(FrameCheck.IGNORED, fid, timestamp=stamp)
        name = None if msg.is_extended_id else _names_by_id().get(fid)
        if name is None:
            self.faults.unknown_id += 1
            return Received(FrameCheck.UNKNOWN_ID, fid, timestamp=stamp)
        frame = _frames()[name]
        if self.node is not None and self.node not in frame.message.receivers:
            return Received(FrameCheck.IGNORED, fid, name, timestamp=stamp)
        data = bytes(msg.data)
        if msg.is_remote_frame or msg.is_fd or len(data) != _FRAME_LENGTH:
            self.faults.wrong_dlc += 1
            return Received(FrameCheck.WRONG_DLC, fid, name, timestamp=stamp)
        status, lost = FrameCheck.OK, 0
        if frame.data_id is not None:
            result = self._checker.check(fid, data, frame.data_id)
            if result.status is e2e.E2EStatus.CRC_ERROR:
                self.faults.crc += 1
                return Received(FrameCheck.CRC_ERROR, fid, name, timestamp=stamp)
            if result.status is e2e.E2EStatus.REPEATED:
                self.faults.counter += 1
                status = FrameCheck.REPEATED
            elif result.status is e2e.E2EStatus.LOST:
                self.faults.counter += 1
                self.faults.lost += result.lost
                status, lost = FrameCheck.LOST, result.lost
        values = decode(name, data)
        return Received(status, fid, name, values, lost, stamp)

    def reset(self) -> None:
        """Forget every frame's counter history (the fault counters are kept)."""
        self._checker.reset()


# ------------------------------------------------------------------------------------ cycle sets


@functools.cache
def _cycle_sets() -> dict[str, tuple[str, ...]]:
    sets: dict[str, list[str]] = {}
    for name in frame_names():
        attr = (_frames()[name].message.dbc.attributes or {}).get(_CYCLE_SET_ATTRIBUTE)  # type: ignore[union-attr]
        if attr is not None and attr.value:
            sets.setdefault(str(attr.value), []).append(name)
    return {k: tuple(v) for k, v in sets.items()}


def cycle_set_frames(set_name: str) -> tuple[str, ...]:
    """The frames of a cycle set (DBC attribute ``CycleSet``), in identifier order.

    Sets: ``SENSORS`` (plant → FSW), ``FSW_TLM`` and ``TRUTH``.
    """
    try:
        return _cycle_sets()[set_name]
    except KeyError:
        raise KeyError(f"no cycle set {set_name!r}; sets: {', '.join(_cycle_sets())}") from None


@dataclass(frozen=True, slots=True)
class CycleSet:
    """All frames of one cycle set for one cycle, merged.

    :ivar cycle: the 16-bit cycle counter k.
    :ivar values: every signal of the set's frames except the E2E fields and ``CYCLE_TAG``.
    :ivar timestamp: receive time of the frame that completed the set.
    """

    cycle: int
    values: Mapping[str, Value]
    timestamp: float = 0.0


@dataclass(slots=True)
class _Pending:
    cycle: int | None = None
    frames: dict[str, Mapping[str, Value]] = field(default_factory=dict)
    tags: dict[str, int] = field(default_factory=dict)


class CycleAssembler:
    """Collect the frames of one cycle set and hand out each cycle once it is complete.

    A set is complete when every frame of the set has been accepted for the same cycle k: frames
    that carry ``CYCLE`` must carry k, frames that carry ``CYCLE_TAG`` must carry k mod 16. A
    frame of another cycle abandons the incomplete set (counted in :attr:`incomplete`).

    :param set_name: ``SENSORS``, ``FSW_TLM`` or ``TRUTH``.
    """

    def __init__(self, set_name: str) -> None:
        self.frames = cycle_set_frames(set_name)
        self.set_name = set_name
        #: Sets abandoned before they were complete.
        self.incomplete = 0
        self._pending = _Pending()
        seen: dict[str, str] = {}
        for name in self.frames:
            signals = _frames()[name].signals
            if _CYCLE_SIGNAL not in signals and _CYCLE_TAG_SIGNAL not in signals:
                raise ValueError(f"{name} has neither {_CYCLE_SIGNAL} nor {_CYCLE_TAG_SIGNAL}")
            for sig in signals - {_CRC_SIGNAL, _COUNTER_SIGNAL, _CYCLE_SIGNAL, _CYCLE_TAG_SIGNAL}:
                if sig in seen:
                    raise ValueError(f"signal {sig} is in both {seen[sig]} and {name}")
                seen[sig] = name
        if not any(_CYCLE_SIGNAL in _frames()[n].signals for n in self.frames):
            raise ValueError(f"cycle set {set_name} has no frame carrying {_CYCLE_SIGNAL}")

    def _abandon(self) -> None:
        if self._pending.frames:
            self.incomplete += 1
        self._pending = _Pending()

    def add(self, received: Received) -> CycleSet | None:
        """Offer a checked frame; return the merged set when this frame completes a cycle."""
        if not received.accepted or received.name not in self.frames or received.values is None:
            return None
        values = received.values
        cycle = int(values[_CYCLE_SIGNAL]) if _CYCLE_SIGNAL in values else None
        tag = cycle & _TAG_MASK if cycle is not None else int(values[_CYCLE_TAG_SIGNAL])
        pending = self._pending
        same_tag = all(t == tag for t in pending.tags.values())
        same_cycle = cycle is None or pending.cycle is None or pending.cycle == cycle
        if not (same_tag and same_cycle):
            self._abandon()
            pending = self._pending
        if cycle is not None:
            pending.cycle = cycle
        pending.frames[received.name] = values
        pending.tags[received.name] = tag
        if pending.cycle is None or len(pending.frames) < len(self.frames):
            return None
        merged: dict[str, Value] = {}
        for name in self.frames:
            for sig, value in pending.frames[name].items():
                if sig not in (_CRC_SIGNAL, _COUNTER_SIGNAL, _CYCLE_TAG_SIGNAL):
                    merged[sig] = value
        done = CycleSet(pending.cycle, merged, received.timestamp)
        self._pending = _Pending()
        return done


# ------------------------------------------------------------------------------------ parameters


def param_signal(index: int) -> str:
    """The signal of ``PARAM_SET`` that carries parameter ``index`` (the multiplexed value).

    :raises KeyError: for an index the DBC does not multiplex.
    """
    name = f"{_PARAM_VALUE_PREFIX}{index:02d}"
    if index < 0 or name not in _frame(_PARAM_FRAME).signals:
        raise KeyError(f"PARAM_SET has no parameter index {index}")
    return name


def param_table_crc(values: Iterable[float]) -> int:
    """CRC-32 of a parameter table as it travels on the bus.

    ``zlib.crc32`` (CRC-32/ISO-HDLC: polynomial 0x04C11DB7 reflected, initial value and final XOR
    0xFFFFFFFF) over the concatenation, in index order 0, 1, …, count−1, of each value's IEEE-754
    binary32 little-endian bytes — exactly bytes 4..7 of its ``PARAM_SET`` frame. Values are rounded
    to binary32 first, as the wire does; NaN payloads are hashed as given.

    :raises OverflowError: a finite value too large for binary32.
    """
    blob = b"".join(struct.pack("<f", float(v)) for v in values)
    return zlib.crc32(blob) & 0xFFFFFFFF


# ------------------------------------------------------------------------------------ bus load


def worst_case_frame_bits(dlc: int = _FRAME_LENGTH, *, extended: bool = False) -> int:
    """Worst-case length in bits of a classic CAN data frame, with bit stuffing and intermission.

    Davis, Burns, Bril and Lukkien (2007), eq. (3): ``g + 8·dlc + 13 + ⌊(g + 8·dlc − 1)/4⌋`` with
    g = 34 stuffable overhead bits for an 11-bit identifier (54 for 29 bits); the 13 unstuffed bits
    are CRC delimiter, ACK slot and delimiter, end of frame and the 3-bit intermission. 135 bits
    for 8 bytes and an 11-bit identifier.
    """
    if not 0 <= dlc <= _FRAME_LENGTH:
        raise ValueError(f"classic CAN carries 0..8 bytes, got {dlc}")
    g = 54 if extended else 34
    return g + 8 * dlc + 13 + (g + 8 * dlc - 1) // 4


def frame_loads(bitrate: int = 1_000_000) -> dict[str, float]:
    """Bus-load fraction of each cyclic frame at ``bitrate`` (worst-case stuffed length / cycle)."""
    if bitrate <= 0 or not math.isfinite(bitrate):
        raise ValueError(f"bit rate must be positive, got {bitrate}")
    loads: dict[str, float] = {}
    for name in frame_names():
        msg = _frames()[name].message
        if msg.cycle_time:
            bits = worst_case_frame_bits(msg.length, extended=bool(msg.is_extended_frame))
            loads[name] = bits / (msg.cycle_time / 1000.0) / bitrate
    return loads


def bus_load(bitrate: int = 1_000_000) -> float:
    """Worst-case bus-load fraction of all cyclic frames at ``bitrate`` (0.224 = 22.4 %).

    On-demand frames (run control, parameter upload) are not included; see docs/bus.md.
    """
    return sum(frame_loads(bitrate).values())
