"""The bus → Rerun recorder: every frame on the bus decoded with the DBC and logged to Rerun.

:class:`RerunRecorder` is a python-can :class:`can.Listener`: put it on a :class:`can.Notifier`, or
call it with every frame a client already receives (``TunerClient(bus, listeners=[rec])``). Each
decoded signal goes to ``/bus/<FRAME>/<SIGNAL>`` (names as written in the DBC) on the timelines

* ``cycle`` — the 10 ms cycle counter k (``CYCLE``, ``CYCLE_ECHO`` or ``CYCLE_TAG`` reconciled with
  the latest full counter of the frame's cycle set; frames without one take the latest k seen);
* ``sim_time`` — k times the bus's base period (the shortest ``GenMsgCycleTime``);
* ``wall_time`` — the frame's receive timestamp, in real-time mode (``wall_time=True``, or once a
  ``SIM_CTRL`` with ``SIM_MODE = REALTIME`` is seen when ``wall_time=None``).

Values are logged in the project's display units (:func:`display_unit`: an angle in degrees, an
angular rate in deg/s, everything else in its DBC unit), as every recording of the project logs
them, so that a bus recording overlays the in-process one (docs/rerun.md, the unit policy); the DBC
and the wire stay in radians. Values are buffered per entity and sent with Rerun's columnar ``send_columns`` every
``flush_frames`` frames (and on :meth:`stop`), so a frame costs a decode and a few list appends.
Events go to ``/events/<kind>`` as ``TextLog`` entries: E2E errors and lost frames (checked by
:class:`bus_defs.receive.Receiver`), flight-software and plant mode changes, simulation commands,
parameter commits and their acknowledgements.

:class:`FrameCapture` is the real-time half: a listener that only keeps each frame (a list append,
no decoding, no Rerun stream and its threads), so that recording costs the nodes no CPU at their
deadlines; :meth:`FrameCapture.replay` hands the kept frames to a :class:`RerunRecorder` after the
run. The recording is the same as a live one (same entities, values, ``cycle``/``sim_time``/
``wall_time`` and events, from the frames' own receive timestamps); only Rerun's automatic
``log_time`` is the time of the conversion. (A bench in a guest is recorded by the host: its
frames come through a file, :mod:`bus_defs.tap`.)

Nothing here knows a control law or physics. ``rerun`` is imported only when a recorder or a stream
is made, so the bus nodes (which import ``bus_defs``) never pay its import time.
"""

from __future__ import annotations

import contextlib
import math
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import can

from bus_defs.database import (
    CYCLE_SIGNAL,
    CYCLE_TAG_SIGNAL,
    counter_modulus,
    cycle_set_frames,
    cycle_time,
    enum_label,
    frame_info,
    frame_names,
)
from bus_defs.receive import FrameCheck, Received, Receiver
from bus_defs.rerun_stream import APP_ID, RecorderError, ViewerError, close_stream, open_stream, rerun_module

__all__ = ["APP_ID", "DEG_PER_RAD", "FrameCapture", "RecorderError", "RerunRecorder", "ViewerError", "close_stream",
           "display_unit", "entity_path", "open_stream", "signal_display"]

#: Degrees per radian: the one conversion of the display units (:func:`display_unit`).
DEG_PER_RAD: Final = 180.0 / math.pi
#: DBC unit → (the unit a recording shows, the factor): angles where a person reads them in degrees
_DISPLAY: Final = {"rad": ("deg", DEG_PER_RAD), "rad/s": ("deg/s", DEG_PER_RAD)}
#: Signals with the cycle counter (``CYCLE`` of a cycle set's header; ``CYCLE_ECHO`` of ``ACT_CMD``).
_CYCLE_SIGNALS: Final = (CYCLE_SIGNAL, "CYCLE_ECHO")
#: The DBC's cycle sets (``CycleSet``): a tagged frame's cycle is reconciled with its own set's header.
_CYCLE_SETS: Final = ("SENSORS", "FSW_TLM", "TRUTH")
#: Mode-like signals whose changes are events: (frame, signal).
_MODE_SIGNALS: Final = (("STATUS_FSW", "FSW_MODE"), ("STATUS_PLANT", "PLANT_STATE"),
                        ("STATUS_TUNER", "TUNER_STATE"))


def display_unit(unit: str) -> tuple[str, float]:
    """(the unit a recording shows, the factor from ``unit``): radians and radians per second in
    degrees and deg/s, every other unit (ft, ft/s, us, gains) as it is (the project's unit policy for
    recordings, docs/rerun.md; the bus itself carries the DBC's units)."""
    return _DISPLAY.get(unit, (unit, 1.0))


def signal_display(frame: str, signal: str) -> tuple[str, float]:
    """:func:`display_unit` of DBC signal ``frame.signal``."""
    return display_unit(frame_info(frame).message.get_signal_by_name(signal).unit or "")


def entity_path(frame: str, signal: str) -> str:
    """The entity path of one DBC signal: ``/bus/<FRAME>/<SIGNAL>``."""
    return f"/bus/{frame}/{signal}"


def _base_period() -> float:
    periods = [p for p in (cycle_time(n) for n in frame_names()) if p]
    return min(periods)


#: One kept frame: receive timestamp, identifier, flags (extended, remote, error), DLC, 8 data bytes.
_RECORD: Final = struct.Struct("<dIBB8s")
_EXTENDED, _REMOTE, _ERROR = 1, 2, 4


class FrameCapture(can.Listener):
    """Keep every frame it hears, undecoded, to be recorded after the run (:meth:`replay`).

    A frame costs one ``struct.pack_into`` into memory allocated (and touched) beforehand, in chunks
    of ``chunk`` frames (22 bytes each): the process does not grow while it listens, which matters in
    a User-Mode Linux guest, where each page the heap grows by is an expensive fault (keeping the
    frame objects themselves cost 20 % more CPU per received frame there than not keeping them).
    Classic CAN only (the bench's sockets never receive CAN FD). Once ``limit`` frames are kept
    (counted in whole chunks: a flood), further frames are only counted in :attr:`dropped`;
    :meth:`replay` then logs an ``/events/capture`` warning saying how many.
    """

    def __init__(self, limit: int = 2_000_000, chunk: int = 65_536) -> None:
        self.limit = limit
        self.chunk = chunk
        self.dropped = 0
        self._full: list[bytearray] = []
        self._buf = bytearray(_RECORD.size * chunk)
        self._n = 0  # frames in _buf

    def __len__(self) -> int:
        return len(self._full) * self.chunk + self._n

    def on_message_received(self, msg: can.Message) -> None:
        if self._n == self.chunk:
            if len(self) >= self.limit:
                self.dropped += 1
                return
            self._full.append(self._buf)
            self._buf = bytearray(_RECORD.size * self.chunk)
            self._n = 0
        _pack_frame(self._buf, self._n * _RECORD.size, msg)
        self._n += 1

    def messages(self) -> Iterator[can.Message]:
        """The kept frames as python-can messages, in the order heard."""
        for buf in [*self._full, self._buf]:
            n = self.chunk if buf is not self._buf else self._n
            yield from _unpack_frames(memoryview(buf)[:n * _RECORD.size])

    def replay(self, recorder: RerunRecorder) -> None:
        """Every kept frame into ``recorder``, in the order heard, then :meth:`RerunRecorder.stop`."""
        for msg in self.messages():
            recorder.on_message_received(msg)
        if self.dropped:
            recorder.note("capture", f"{self.dropped} frames not kept (more than {len(self)} in one run)", "WARN")
        recorder.stop()


def _pack_frame(buf: bytearray, offset: int, msg: can.Message) -> None:
    """``msg`` as one 22-byte record (receive timestamp, identifier, flags, DLC, data) at ``offset``."""
    flags = (_EXTENDED if msg.is_extended_id else 0) | (_REMOTE if msg.is_remote_frame else 0) | (
        _ERROR if msg.is_error_frame else 0)
    _RECORD.pack_into(buf, offset, msg.timestamp, msg.arbitration_id, flags, msg.dlc, bytes(msg.data[:8]))


def _unpack_frames(data: bytes | memoryview) -> Iterator[can.Message]:
    """The python-can messages of whole records in ``data`` (22 bytes each: :func:`pack_frame`)."""
    for stamp, fid, flags, dlc, payload in _RECORD.iter_unpack(data):
        remote = bool(flags & _REMOTE)
        yield can.Message(timestamp=stamp, arbitration_id=fid, is_extended_id=bool(flags & _EXTENDED),
                          is_remote_frame=remote, is_error_frame=bool(flags & _ERROR), dlc=dlc,
                          data=None if remote else payload[:dlc], check=False)


@dataclass(slots=True)
class _Column:
    cycle: list[int] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)
    value: list[float] = field(default_factory=list)
    scale: float = 1.0  # DBC unit → display unit


class RerunRecorder(can.Listener):
    """Decode every frame with the DBC and log it to a Rerun recording (see the module doc).

    :param recording: a ``rerun.RecordingStream`` (e.g. from :func:`open_stream`).
    :param flush_frames: frames buffered between two columnar sends.
    :param wall_time: log the ``wall_time`` timeline: ``True``, ``False``, or ``None`` (from the
        first ``SIM_CTRL`` that says real time).
    :param colors: the series colour of some entities (``/bus/<FRAME>/<SIGNAL>`` → RGB); Rerun picks the rest.
    :param widths: the series line width of some entities (UI points).
    """

    def __init__(self, recording: Any, *, flush_frames: int = 2000, wall_time: bool | None = None,
                 colors: Mapping[str, tuple[int, int, int]] | None = None,
                 widths: Mapping[str, float] | None = None) -> None:
        self._rr = rerun_module()
        self.colors = dict(colors or {})
        self.widths = dict(widths or {})
        self.recording = recording
        self.flush_frames = flush_frames
        self.wall_time = wall_time
        self.period = _base_period()
        self.rx = Receiver(None)
        self.frames = 0
        self.events = 0
        #: accepted frames per name
        self.counts: dict[str, int] = {}
        self._cycle = 0
        self._buffers: dict[str, _Column] = {}
        self._columns: dict[str, dict[str, _Column]] = {}  # frame → signal → its entity's buffer
        self._pending = 0
        self._modes: dict[tuple[str, str], int] = {}
        self._tag_moduli = {n: counter_modulus(n, CYCLE_TAG_SIGNAL) for n in frame_names()
                            if CYCLE_TAG_SIGNAL in frame_info(n).signals}
        self._cycle_modulus = counter_modulus("TRUTH_1", CYCLE_SIGNAL)
        self._set_of = {f: group for group in _CYCLE_SETS for f in cycle_set_frames(group)}
        self._set_cycle: dict[str, int] = {}  # cycle set → the latest full counter of its header
        self._stopped = False
        self._declare_series()

    def _declare_series(self) -> None:
        """Static names (with display units) per signal, so the viewer's legends read ``ALPHA [deg]``,
        and the colours and widths asked for (entity path → RGB, UI points)."""
        for name in frame_names():
            for sig in frame_info(name).message.signals:
                unit, _ = display_unit(sig.unit or "")
                label = f"{name}.{sig.name}" + (f" [{unit}]" if unit else "")
                path = entity_path(name, sig.name)
                color, width = self.colors.get(path), self.widths.get(path)
                self.recording.log(path, self._rr.SeriesLines(names=label, colors=None if color is None else [color],
                                                              widths=None if width is None else [width]), static=True)

    # ------------------------------------------------------------------ can.Listener

    def on_message_received(self, msg: can.Message) -> None:
        if self._stopped:
            return
        self.frames += 1
        got = self.rx.check(msg)
        if got.status not in (FrameCheck.OK, FrameCheck.IGNORED):
            self._e2e_event(got)
        if got.accepted and got.values is not None and got.name is not None:
            self.counts[got.name] = self.counts.get(got.name, 0) + 1
            self._record(got.name, got.values, got.timestamp)
        self._pending += 1
        if self._pending >= self.flush_frames:
            self.flush()

    def on_error(self, exc: Exception) -> None:
        self._event("bus", f"bus error: {exc}", "ERROR")

    def note(self, kind: str, text: str, level: str = "INFO") -> None:
        """An event ``/events/<kind>`` at the latest cycle (e.g. what a capture could not keep)."""
        self._event(kind, text, level)

    def stop(self) -> None:
        """Send what is buffered and start the stream's flush (the listener ignores frames afterwards;
        :func:`close_stream` waits for it and says what a viewer that went away did not get)."""
        if self._stopped:
            return
        self.flush()
        with contextlib.suppress(RuntimeError):  # a viewer gone: close_stream reports it
            self.recording.flush(timeout_sec=0.0)
        self._stopped = True

    # ------------------------------------------------------------------ recording

    def _frame_cycle(self, name: str, values: Mapping[str, Any]) -> int:
        """A frame's cycle k: its own counter, else its ``CYCLE_TAG`` against the latest full counter of
        its own cycle set (in real time another sender's frames of an older cycle may come between a
        set's header and its tagged frames), else the latest k seen."""
        group = self._set_of.get(name)
        for sig in _CYCLE_SIGNALS:
            if sig in values:
                self._cycle = int(values[sig])
                if group is not None:
                    self._set_cycle[group] = self._cycle
                return self._cycle
        if CYCLE_TAG_SIGNAL in values:
            mod = self._tag_moduli[name]
            last = self._set_cycle.get(group, self._cycle) if group is not None else self._cycle
            k = last - ((last - int(values[CYCLE_TAG_SIGNAL])) % mod)
            return k if k >= 0 else int(values[CYCLE_TAG_SIGNAL])
        return self._cycle

    def _record(self, name: str, values: Mapping[str, Any], stamp: float) -> None:
        if name == "SIM_CTRL":
            self._sim_ctrl(values)
        k = self._frame_cycle(name, values)
        columns = self._columns.get(name)
        if columns is None:
            columns = self._columns[name] = {}
        for sig, value in values.items():
            col = columns.get(sig)
            if col is None:
                col = columns[sig] = self._buffers[entity_path(name, sig)] = _Column(
                    scale=signal_display(name, sig)[1])
            col.cycle.append(k)
            col.wall.append(stamp)
            col.value.append(value)
        self._frame_events(name, values)

    def flush(self) -> None:
        """Send every buffered column (one ``send_columns`` per entity)."""
        import numpy as np

        rr = self._rr
        wall = bool(self.wall_time)
        for path, col in self._buffers.items():
            if not col.cycle:
                continue
            cycles = np.asarray(col.cycle, dtype=np.int64)
            indexes = [rr.TimeColumn("cycle", sequence=cycles),
                       rr.TimeColumn("sim_time", duration=cycles * self.period)]
            if wall:
                indexes.append(rr.TimeColumn("wall_time", timestamp=np.asarray(col.wall, dtype=np.float64)))
            rr.send_columns(path, indexes=indexes,
                            columns=rr.Scalars.columns(scalars=np.asarray(col.value, dtype=np.float64) * col.scale),
                            recording=self.recording)
            col.cycle.clear()
            col.wall.clear()
            col.value.clear()
        self._pending = 0

    # ------------------------------------------------------------------ events

    def _event(self, kind: str, text: str, level: str = "INFO", stamp: float | None = None) -> None:
        rr = self._rr
        rec = self.recording
        rec.set_time("cycle", sequence=self._cycle)
        rec.set_time("sim_time", duration=self._cycle * self.period)
        if self.wall_time and stamp:
            rec.set_time("wall_time", timestamp=stamp)
        rec.log(f"/events/{kind}", rr.TextLog(text, level=level))
        self.events += 1

    def _e2e_event(self, got: Received) -> None:
        name = got.name or f"0x{got.frame_id:03X}"
        lost = f" ({got.lost} frames lost)" if got.lost else ""
        self._event("lost" if got.status is FrameCheck.LOST else "e2e", f"{name}: {got.status.name}{lost}",
                    "WARN", got.timestamp)

    def _sim_ctrl(self, values: Mapping[str, Any]) -> None:
        cmd = enum_label("SIM_CTRL", "CMD", int(values["CMD"]), strict=False)
        mode = enum_label("SIM_CTRL", "SIM_MODE", int(values["SIM_MODE"]), strict=False)
        if self.wall_time is None and mode == "REALTIME":
            self.wall_time = True
        if cmd == "RESET":
            self._cycle = 0
            self._set_cycle.clear()
        self._event("sim_ctrl", f"SIM_CTRL {cmd} ({mode}, case {int(values['CASE_NUM'])}, seed {int(values['SEED'])})")

    def _frame_events(self, name: str, values: Mapping[str, Any]) -> None:
        for frame, sig in _MODE_SIGNALS:
            if name == frame and sig in values:
                v = int(values[sig])
                old = self._modes.get((frame, sig))
                if old != v:
                    self._modes[(frame, sig)] = v
                    before = "-" if old is None else enum_label(frame, sig, old, strict=False)
                    self._event("mode", f"{frame}.{sig}: {before} -> {enum_label(frame, sig, v, strict=False)}")
        if name == "PARAM_COMMIT":
            self._event("param", f"PARAM_COMMIT of {int(values['PARAM_COUNT'])} parameters, "
                        f"version {int(values['TABLE_VERSION'])}, freshness {int(values['FRESHNESS'])}"
                        + (" (rollback)" if int(values["ROLLBACK"]) else ""))
        elif name == "PARAM_ACK" and enum_label("PARAM_ACK", "ACK_OF", int(values["ACK_OF"]), strict=False) == "COMMIT":
            reason = enum_label("PARAM_ACK", "REASON", int(values["REASON"]), strict=False)
            self._event("param", f"PARAM_ACK COMMIT: {reason}, table CRC 0x{int(values['TABLE_CRC']):08X}",
                        "INFO" if reason == "OK" else "WARN")
