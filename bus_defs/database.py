"""The DBC file loaded once with cantools, and the facts other modules look up in it.

Frame names, identifiers, cycle times, E2E protection, value tables, LSBs, counter widths, cycle
sets, parameter slots and the bus load all come from ``boost_sil.dbc``: nothing here re-declares a
fact the DBC states.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import cantools
from cantools.database.can import Database, Message, Signal

from bus_defs import e2e

__all__ = [
    "COUNTER_SIGNAL",
    "CRC_SIGNAL",
    "CYCLE_SIGNAL",
    "CYCLE_TAG_SIGNAL",
    "DBC_PATH",
    "FRAME_LENGTH",
    "FrameInfo",
    "bus_load",
    "counter_modulus",
    "cycle_set_frames",
    "cycle_time",
    "enum_label",
    "enum_value",
    "frame_id",
    "frame_info",
    "frame_loads",
    "frame_name",
    "frame_names",
    "is_protected",
    "load_db",
    "lookup_id",
    "message",
    "param_signal",
    "param_signals",
    "signal",
    "signal_lsb",
    "worst_case_frame_bits",
]

#: The DBC file (package data); give it to ``cantools decode``/``cantools dump`` on the command line.
DBC_PATH: Final = Path(__file__).with_name("boost_sil.dbc")

#: The E2E profile 2 CRC signal of a protected frame (filled in by the codec).
CRC_SIGNAL: Final = "E2E_CRC"
#: The E2E profile 2 sequence-counter signal of a protected frame (filled in by the codec).
COUNTER_SIGNAL: Final = "E2E_CTR"
#: The full cycle counter k of a cycle set's header (and of both sensor frames).
CYCLE_SIGNAL: Final = "CYCLE"
#: The low bits of k carried by the other frames of a cycle set.
CYCLE_TAG_SIGNAL: Final = "CYCLE_TAG"
#: Classic CAN: every frame of this bus has 8 data bytes.
FRAME_LENGTH: Final = 8
_CYCLE_SET_ATTRIBUTE: Final = "CycleSet"
_PARAM_FRAME: Final = "PARAM_SET"
_PARAM_MULTIPLEXER: Final = "PARAM_INDEX"


@functools.cache
def load_db() -> Database:
    """Load ``boost_sil.dbc`` once (strict: overlapping or oversized signals are an error)."""
    db = cantools.database.load_file(DBC_PATH, database_format="dbc", strict=True)
    if not isinstance(db, Database):  # pragma: no cover - a DBC always loads as a CAN database
        raise TypeError(f"{DBC_PATH} did not load as a CAN database")
    return db


@dataclass(frozen=True, slots=True)
class FrameInfo:
    """What the codec and the receiver need to know about one frame, computed once.

    :ivar message: the cantools message.
    :ivar data_id: the E2E data ID, ``None`` for an unprotected frame.
    :ivar signals: the names of the frame's signals.
    :ivar enums: the raw values each enumerated signal (one with a ``VAL_`` table) may take.
    """

    message: Message
    data_id: int | None
    signals: frozenset[str]
    enums: Mapping[str, frozenset[int]]


@functools.cache
def _frames() -> dict[str, FrameInfo]:
    return {
        msg.name: FrameInfo(
            msg,
            e2e.data_id_of(msg),
            frozenset(s.name for s in msg.signals),
            {s.name: frozenset(int(v) for v in s.choices) for s in msg.signals if s.choices},
        )
        for msg in load_db().messages
    }


@functools.cache
def _names_by_id() -> dict[int, str]:
    return {f.message.frame_id: name for name, f in _frames().items()}


def frame_info(name: str) -> FrameInfo:
    """The :class:`FrameInfo` of frame ``name``.

    :raises KeyError: for a name not in the DBC (the message lists the frames).
    """
    try:
        return _frames()[name]
    except KeyError:
        raise KeyError(f"no frame {name!r} in {DBC_PATH.name}; frames: {', '.join(_frames())}") from None


def lookup_id(identifier: int) -> str | None:
    """The name of the frame with ``identifier``, or ``None`` (never raises)."""
    return _names_by_id().get(identifier)


def frame_names() -> tuple[str, ...]:
    """All frame names, in identifier (priority) order."""
    return tuple(sorted(_frames(), key=lambda n: _frames()[n].message.frame_id))


def message(name: str) -> Message:
    """The cantools message of frame ``name`` (for signal metadata: units, ranges, comments)."""
    return frame_info(name).message


def signal(frame: str, name: str) -> Signal:
    """The cantools signal ``name`` of ``frame``."""
    return message(frame).get_signal_by_name(name)


def frame_id(name: str) -> int:
    """The 11-bit identifier of frame ``name``."""
    return int(frame_info(name).message.frame_id)


def frame_name(identifier: int) -> str:
    """The name of the frame with ``identifier``.

    :raises KeyError: for an identifier not in the DBC.
    """
    name = lookup_id(identifier)
    if name is None:
        raise KeyError(f"no frame with identifier 0x{identifier:03X} in {DBC_PATH.name}")
    return name


def cycle_time(name: str) -> float | None:
    """The cycle time of frame ``name`` in seconds (DBC ``GenMsgCycleTime``), ``None`` if on demand."""
    ms = frame_info(name).message.cycle_time
    return None if ms is None else ms / 1000.0


def is_protected(name: str) -> bool:
    """Whether frame ``name`` carries the E2E CRC and counter (it has an ``E2EDataID``)."""
    return frame_info(name).data_id is not None


def enum_value(frame: str, signal_name: str, label: str) -> int:
    """The integer of ``label`` in the value table of ``signal_name`` in ``frame``."""
    for number, text in (signal(frame, signal_name).choices or {}).items():
        if str(text) == label:
            return int(number)
    raise KeyError(f"{frame}.{signal_name} has no value {label!r}")


def enum_label(frame: str, signal_name: str, value: int, *, strict: bool = True) -> str:
    """The label of integer ``value`` in the value table of ``signal_name`` in ``frame``.

    A value outside the table is :class:`KeyError`, or, with ``strict=False`` (a frame no MAC vouched
    for: anyone can put any bits on the bus), the number followed by ``?``."""
    choices = signal(frame, signal_name).choices
    if choices is None or value not in choices:
        if not strict:
            return f"{value}?"
        raise KeyError(f"{frame}.{signal_name} has no value {value}")
    return str(choices[value])


def signal_lsb(frame: str, signal_name: str) -> float:
    """The LSB (DBC scale) of ``signal_name`` in ``frame``: the resolution of its wire format."""
    return float(signal(frame, signal_name).scale)


def counter_modulus(frame: str, signal_name: str) -> int:
    """The modulus of a wrapping or saturating counter signal: 2 ** (its DBC bit length).

    ``counter_modulus("SENSORS_IMU", "CYCLE")`` is 65536 (the cycle counter wraps 65535 → 0);
    ``counter_modulus("FSW_TLM_2", "CYCLE_TAG")`` is 16 (the tag is k mod 16).

    :raises ValueError: the signal is not an unsigned integer with LSB 1 and no offset.
    """
    sig = signal(frame, signal_name)
    if sig.is_float or sig.is_signed or sig.scale != 1 or sig.offset != 0:
        raise ValueError(f"{frame}.{signal_name} is not an unsigned integer counter")
    return 1 << int(sig.length)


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


# ------------------------------------------------------------------------------------ parameters


@functools.cache
def param_signals() -> tuple[str, ...]:
    """The named value signals of ``PARAM_SET``, in multiplexer (parameter index) order."""
    slots: dict[int, str] = {}
    for sig in message(_PARAM_FRAME).signals:
        for index in sig.multiplexer_ids or ():
            if sig.multiplexer_signal == _PARAM_MULTIPLEXER:
                slots[int(index)] = sig.name
    if sorted(slots) != list(range(len(slots))):
        raise ValueError(f"{_PARAM_FRAME}: parameter indices must be 0..n-1, got {sorted(slots)}")
    return tuple(slots[i] for i in range(len(slots)))


def param_signal(index: int) -> str:
    """The signal of ``PARAM_SET`` that carries parameter ``index`` (its named, multiplexed value).

    :raises KeyError: for an index the DBC does not multiplex.
    """
    names = param_signals()
    if not 0 <= index < len(names):
        raise KeyError(f"{_PARAM_FRAME} has no parameter index {index} (0..{len(names) - 1})")
    return names[index]


# ------------------------------------------------------------------------------------ bus load


def worst_case_frame_bits(dlc: int = FRAME_LENGTH, *, extended: bool = False) -> int:
    """Worst-case length in bits of a classic CAN data frame, with bit stuffing and intermission.

    Davis, Burns, Bril and Lukkien (2007), eq. (3): ``g + 8·dlc + 13 + ⌊(g + 8·dlc − 1)/4⌋`` with
    g = 34 stuffable overhead bits for an 11-bit identifier (54 for 29 bits); the 13 unstuffed bits
    are CRC delimiter, ACK slot and delimiter, end of frame and the 3-bit intermission. 135 bits
    for 8 bytes and an 11-bit identifier.
    """
    if not 0 <= dlc <= FRAME_LENGTH:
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
