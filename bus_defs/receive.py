"""The receive side: check every CAN frame, count faults, assemble cycle sets.

``Receiver(node).check(msg)`` classifies one frame (:class:`FrameCheck`) and decodes it when its
data may be used; :class:`CycleAssembler` merges the frames of one cycle set once all of them
arrived for the same cycle.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Final

import can

from bus_defs import e2e
from bus_defs.codec import Value, decode, payload_crc32
from bus_defs.cycle_auth import authenticated_frames
from bus_defs.database import (
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    CYCLE_SIGNAL,
    CYCLE_TAG_SIGNAL,
    FRAME_LENGTH,
    counter_modulus,
    cycle_set_frames,
    frame_info,
    load_db,
    lookup_id,
)
from bus_defs.database import frame_id as lookup_id_of

__all__ = [
    "CheckedPair",
    "CycleAssembler",
    "CycleGate",
    "CycleSet",
    "FaultCounters",
    "FrameCheck",
    "PairResult",
    "Received",
    "Receiver",
]

_FAULTS_FRAME: Final = "FAULTS_FSW"

#: What :meth:`Receiver.check` found in one received CAN frame: every :class:`bus_defs.e2e.E2EStatus`
#: (``OK``, ``LOST``, ``REPEATED``, ``CRC_ERROR``, same names and values) plus the outcomes that
#: happen before any E2E check:
#:
#: * ``WRONG_DLC`` — known identifier but not 8 data bytes (also a remote or CAN FD frame); no data;
#: * ``UNKNOWN_ID`` — identifier not in the DBC, or an extended (29-bit) identifier; no data;
#: * ``IGNORED`` — a known frame this node does not receive, or an error frame: not counted;
#: * ``OUT_OF_CYCLE`` — CRC good but the node's cycle gate refused the frame's cycle index (a
#:   replay or a frame of another cycle): counted, and no receiver state (E2E counter history)
#:   is touched, so the genuine frame that follows is still accepted.
#:
#: An unprotected frame (no ``E2EDataID``) of the right length is ``OK``.
FrameCheck = enum.Enum(  # type: ignore[misc]
    "FrameCheck",
    [(s.name, s.value) for s in e2e.E2EStatus]
    + [("WRONG_DLC", "wrong_dlc"), ("UNKNOWN_ID", "unknown_id"), ("IGNORED", "ignored"),
       ("OUT_OF_CYCLE", "out_of_cycle")],
    module=__name__,
)

#: A node's cycle gate: ``gate(name, values)`` → True (use the frame), False (a frame of the wrong
#: cycle: OUT_OF_CYCLE), None (not wanted now: IGNORED). Called only for frames whose CRC is good,
#: before the E2E counter history is updated.
CycleGate = Callable[[str, Mapping[str, Value]], "bool | None"]
_ACCEPTED: Final = frozenset(FrameCheck[s.name] for s in e2e.E2EStatus if e2e.E2EResult(s, 0).accepted)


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
    :ivar payload: the 8 data bytes when ``values`` is given (for check values over a payload).
    """

    status: FrameCheck
    frame_id: int
    name: str | None = None
    values: Mapping[str, Value] | None = None
    lost: int = 0
    timestamp: float = 0.0
    payload: bytes = b""

    @property
    def accepted(self) -> bool:
        """Whether the frame's values may be used (status OK or LOST)."""
        return self.status in _ACCEPTED


@dataclass(slots=True)
class FaultCounters:
    """Receive-side fault counters of one node (unbounded here; saturated on the wire).

    ``stale`` is the node's to count (only it knows its timeouts); the others are counted by
    :class:`Receiver`. ``out_of_cycle`` (frames the cycle gate refused) goes on the wire inside
    STALE (a frame of a cycle not expected).
    """

    lost: int = 0
    stale: int = 0
    crc: int = 0
    counter: int = 0
    unknown_id: int = 0
    wrong_dlc: int = 0
    out_of_cycle: int = 0

    def as_signals(self) -> dict[str, int]:
        """The counters as the signals of a ``FAULTS_<node>`` frame, saturated at their field's
        largest value (255 for the DBC's 8-bit fields), with ``SATURATED`` = 1 once any of them is."""
        raw = {
            "LOST": self.lost,
            "STALE": self.stale + self.out_of_cycle,
            "CRC_ERR": self.crc,
            "CTR_ERR": self.counter,
            "UNKNOWN_ID": self.unknown_id,
            "WRONG_DLC": self.wrong_dlc,
        }
        top = {k: counter_modulus(_FAULTS_FRAME, k) - 1 for k in raw}
        out = {k: min(v, top[k]) for k, v in raw.items()}
        out["SATURATED"] = int(any(v > top[k] for k, v in raw.items()))
        return out


_E2E_FAULT: Final = {e2e.E2EStatus.REPEATED: "counter", e2e.E2EStatus.LOST: "counter"}


class Receiver:
    """Receiver side: classify every received CAN frame and count faults.

    :param node: the DBC node this receiver belongs to (``PLANT``, ``FSW``, ``TUNER``,
        ``RECORDER``); frames not addressed to it are :attr:`FrameCheck.IGNORED`. ``None``
        checks every frame.
    :param deferred: frames whose E2E counter is checked only once their MAC verified
        (:meth:`confirm`); default: every frame a MAC decides on (:func:`bus_defs.cycle_auth.authenticated_frames`),
        so that no frame without authentication advances the counter history (docs/security.md).
    """

    def __init__(self, node: str | None = None, deferred: frozenset[str] | None = None) -> None:
        nodes = {n.name for n in load_db().nodes}
        if node is not None and node not in nodes:
            raise ValueError(f"unknown node {node!r}; nodes: {', '.join(sorted(nodes))}")
        self.node = node
        #: the frames this node receives (None: every frame), looked up once
        self._receives = None if node is None else frozenset(
            m.name for m in load_db().messages if node in m.receivers)
        self.faults = FaultCounters()
        #: every frame handed to :meth:`check` (the base the counters account against)
        self.seen = 0
        self._checker = e2e.CounterChecker()
        self._deferred = frozenset(lookup_id_of(n) for n in (authenticated_frames() if deferred is None else deferred))

    def check(self, msg: can.Message, gate: CycleGate | None = None) -> Received:
        """Check one frame from ``bus.recv()``; never raises for bad input.

        :param gate: the node's cycle gate (:data:`CycleGate`) for this frame, if any."""
        self.seen += 1
        fid = int(msg.arbitration_id)
        stamp = float(msg.timestamp)
        if msg.is_error_frame:
            return Received(FrameCheck.IGNORED, fid, timestamp=stamp)
        name = None if msg.is_extended_id else lookup_id(fid)
        if name is None:
            self.faults.unknown_id += 1
            return Received(FrameCheck.UNKNOWN_ID, fid, timestamp=stamp)
        frame = frame_info(name)
        if self._receives is not None and name not in self._receives:
            return Received(FrameCheck.IGNORED, fid, name, timestamp=stamp)
        data = bytes(msg.data)
        if msg.is_remote_frame or msg.is_fd or len(data) != FRAME_LENGTH:
            self.faults.wrong_dlc += 1
            return Received(FrameCheck.WRONG_DLC, fid, name, timestamp=stamp)
        status, lost = FrameCheck.OK, 0
        if frame.data_id is not None and not e2e.verify_crc(data, frame.data_id):
            self.faults.crc += 1
            return Received(FrameCheck.CRC_ERROR, fid, name, timestamp=stamp)
        values = None
        if gate is not None:
            values = decode(name, data)
            verdict = gate(name, values)
            if verdict is None:
                return Received(FrameCheck.IGNORED, fid, name, timestamp=stamp)
            if not verdict:
                self.faults.out_of_cycle += 1
                return Received(FrameCheck.OUT_OF_CYCLE, fid, name, timestamp=stamp)
        if frame.data_id is not None and fid not in self._deferred:
            result = self._checker.check(fid, data, frame.data_id)
            status, lost = FrameCheck[result.status.name], result.lost
            if result.status is e2e.E2EStatus.CRC_ERROR:
                self.faults.crc += 1
                return Received(status, fid, name, timestamp=stamp)
            if result.status in _E2E_FAULT:
                self.faults.counter += 1
            self.faults.lost += lost
        return Received(status, fid, name, values if values is not None else decode(name, data), lost, stamp, data)

    def confirm(self, frame_id: int, payload: bytes) -> int:
        """An authenticated frame's E2E counter, checked now (its MAC verified): the frames lost
        before it (counted as LOST and CTR_ERR, as :meth:`check` counts them for other frames)."""
        name = lookup_id(frame_id)
        data_id = frame_info(name).data_id if name is not None else None
        if data_id is None:
            return 0
        result = self._checker.check(frame_id, payload, data_id)
        if result.status in _E2E_FAULT:
            self.faults.counter += 1
        self.faults.lost += result.lost
        return result.lost

    def reset(self, frame_id: int | None = None) -> None:
        """Forget one frame's (or every frame's) counter history (the fault counters are kept)."""
        self._checker.reset(frame_id)


# ------------------------------------------------------------------------------------ cycle sets


@dataclass(frozen=True, slots=True)
class CycleSet:
    """All frames of one cycle set for one cycle, merged.

    :ivar cycle: the cycle counter k (modulo :func:`bus_defs.database.counter_modulus` of ``CYCLE``).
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
    that carry ``CYCLE`` must carry k, frames that carry ``CYCLE_TAG`` must carry k modulo the
    tag's modulus (16 for its 4 DBC bits). A frame of another cycle abandons the incomplete set
    (counted in :attr:`incomplete`).

    :param set_name: ``SENSORS``, ``FSW_TLM`` or ``TRUTH``.
    """

    def __init__(self, set_name: str) -> None:
        self.frames = cycle_set_frames(set_name)
        self.set_name = set_name
        #: Sets abandoned before they were complete.
        self.incomplete = 0
        self._pending = _Pending()
        self._tag_modulus = self._check_layout()

    def _check_layout(self) -> int:
        """Check the set's frames can be merged; return the modulus of its tags."""
        seen: dict[str, str] = {}
        moduli = set()
        for name in self.frames:
            signals = frame_info(name).signals
            if CYCLE_SIGNAL not in signals and CYCLE_TAG_SIGNAL not in signals:
                raise ValueError(f"{name} has neither {CYCLE_SIGNAL} nor {CYCLE_TAG_SIGNAL}")
            if CYCLE_TAG_SIGNAL in signals:
                moduli.add(counter_modulus(name, CYCLE_TAG_SIGNAL))
            for sig in signals - {CRC_SIGNAL, COUNTER_SIGNAL, CYCLE_SIGNAL, CYCLE_TAG_SIGNAL}:
                if sig in seen:
                    raise ValueError(f"signal {sig} is in both {seen[sig]} and {name}")
                seen[sig] = name
        if not any(CYCLE_SIGNAL in frame_info(n).signals for n in self.frames):
            raise ValueError(f"cycle set {self.set_name} has no frame carrying {CYCLE_SIGNAL}")
        if len(moduli) > 1:
            raise ValueError(f"cycle set {self.set_name}: {CYCLE_TAG_SIGNAL} widths differ")
        header = next(n for n in self.frames if CYCLE_SIGNAL in frame_info(n).signals)
        return moduli.pop() if moduli else counter_modulus(header, CYCLE_SIGNAL)

    def _abandon(self) -> None:
        if self._pending.frames:
            self.incomplete += 1
        self._pending = _Pending()

    def add(self, received: Received) -> CycleSet | None:
        """Offer a checked frame; return the merged set when this frame completes a cycle."""
        if not received.accepted or received.name not in self.frames or received.values is None:
            return None
        values = received.values
        cycle = int(values[CYCLE_SIGNAL]) if CYCLE_SIGNAL in values else None
        tag = cycle % self._tag_modulus if cycle is not None else int(values[CYCLE_TAG_SIGNAL])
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
                if sig not in (CRC_SIGNAL, COUNTER_SIGNAL, CYCLE_TAG_SIGNAL):
                    merged[sig] = value
        done = CycleSet(pending.cycle, merged, received.timestamp)
        self._pending = _Pending()
        return done


# ------------------------------------------------------------------------------------ checked pairs


@dataclass(frozen=True, slots=True)
class PairResult:
    """A check frame and the value frame it vouches for.

    :ivar check: the signals of the E2E-protected check frame (e.g. ``SIM_RESULT``).
    :ivar value: the signals of the value frame (e.g. ``SIM_MAX_ALPHA``), or ``None`` when no value
        frame matching the check value arrived: then the value must not be used.
    """

    check: Mapping[str, Value]
    value: Mapping[str, Value] | None

    @property
    def verified(self) -> bool:
        """Whether :attr:`value` is the one the sender vouched for."""
        return self.value is not None


class CheckedPair:
    """Trust a frame without E2E header (it is all payload, e.g. a binary64) only when the
    E2E-protected frame sent after it carries the CRC-32 of its 8 bytes.

    ``add`` every checked frame; it returns a :class:`PairResult` when the check frame arrives.
    A value frame whose bytes do not match the check value (corrupted, or left over from another
    run) is refused and counted in :attr:`refused`; each value frame is used at most once.

    :param value_frame: the unprotected frame (default ``SIM_MAX_ALPHA``).
    :param check_frame: the protected frame that vouches for it (default ``SIM_RESULT``).
    :param check_signal: the signal of ``check_frame`` holding :func:`bus_defs.codec.payload_crc32`
        of the value frame's payload (default ``MAX_ALPHA_CRC``).
    """

    def __init__(
        self,
        value_frame: str = "SIM_MAX_ALPHA",
        check_frame: str = "SIM_RESULT",
        check_signal: str = "MAX_ALPHA_CRC",
    ) -> None:
        if frame_info(check_frame).data_id is None:
            raise ValueError(f"{check_frame} must be E2E protected to vouch for {value_frame}")
        if check_signal not in frame_info(check_frame).signals:
            raise ValueError(f"{check_frame} has no signal {check_signal}")
        frame_info(value_frame)  # must exist
        self.value_frame, self.check_frame, self.check_signal = value_frame, check_frame, check_signal
        #: Check frames whose value frame was missing or did not match.
        self.refused = 0
        self._value: Received | None = None

    def reset(self) -> None:
        """Forget a value frame not yet vouched for (e.g. at the start of a run)."""
        self._value = None

    def add(self, received: Received) -> PairResult | None:
        """Offer a checked frame; return the pair when it is the (accepted) check frame."""
        if not received.accepted or received.values is None:
            return None
        if received.name == self.value_frame:
            self._value = received
            return None
        if received.name != self.check_frame:
            return None
        value, self._value = self._value, None
        expected = int(received.values[self.check_signal])
        if value is None or value.values is None or payload_crc32(value.payload) != expected:
            self.refused += 1
            return PairResult(received.values, None)
        return PairResult(received.values, value.values)
