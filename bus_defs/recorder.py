"""The bus → Rerun recorder: every frame on the bus decoded with the DBC and logged to Rerun.

:class:`RerunRecorder` is a python-can :class:`can.Listener`: put it on a :class:`can.Notifier`, or
call it with every frame a client already receives (``TunerClient(bus, listeners=[rec])``). Each
decoded signal goes to ``/bus/<FRAME>/<SIGNAL>`` (names as written in the DBC) on the timelines

* ``cycle`` — the 10 ms cycle counter k (``CYCLE``, ``CYCLE_ECHO`` or ``CYCLE_TAG`` reconciled with
  the latest full counter of the frame's cycle set; frames without one take the latest k seen);
* ``sim_time`` — k times the bus's base period (the shortest ``GenMsgCycleTime``);
* ``wall_time`` — the frame's receive timestamp, in real-time mode (``wall_time=True``, or once a
  ``SIM_CTRL`` with ``SIM_MODE = REALTIME`` is seen when ``wall_time=None``).

Values are buffered per entity and sent with Rerun's columnar ``send_columns`` every
``flush_frames`` frames (and on :meth:`stop`), so a frame costs a decode and a few list appends.
Events go to ``/events/<kind>`` as ``TextLog`` entries: E2E errors and lost frames (checked by
:class:`bus_defs.receive.Receiver`), flight-software and plant mode changes, simulation commands,
parameter commits and their acknowledgements.

:class:`FrameCapture` is the real-time half: a listener that only keeps each frame (a list append,
no decoding, no Rerun stream and its threads), so that recording costs the nodes no CPU at their
deadlines; :meth:`FrameCapture.replay` hands the kept frames to a :class:`RerunRecorder` after the
run. The recording is the same as a live one (same entities, values, ``cycle``/``sim_time``/
``wall_time`` and events, from the frames' own receive timestamps); only Rerun's automatic
``log_time`` is the time of the conversion.

Nothing here knows a control law or physics. ``rerun`` is imported only when a recorder or a stream
is made, so the bus nodes (which import ``bus_defs``) never pay its import time.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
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
from bus_defs.errors import BusDefsError
from bus_defs.receive import FrameCheck, Received, Receiver

__all__ = ["APP_ID", "FrameCapture", "RecorderError", "RerunRecorder", "close_stream", "entity_path", "open_stream"]

#: The Rerun application id of every recording this project writes.
APP_ID: Final = "acldt_sil"
#: Signals with the cycle counter (``CYCLE`` of a cycle set's header; ``CYCLE_ECHO`` of ``ACT_CMD``).
_CYCLE_SIGNALS: Final = (CYCLE_SIGNAL, "CYCLE_ECHO")
#: The DBC's cycle sets (``CycleSet``): a tagged frame's cycle is reconciled with its own set's header.
_CYCLE_SETS: Final = ("SENSORS", "FSW_TLM", "TRUTH")
#: Mode-like signals whose changes are events: (frame, signal).
_MODE_SIGNALS: Final = (("STATUS_FSW", "FSW_MODE"), ("STATUS_PLANT", "PLANT_STATE"),
                        ("STATUS_TUNER", "TUNER_STATE"))


class RecorderError(BusDefsError, RuntimeError):
    """A recording cannot be written or a viewer cannot be reached; the message says why."""


def entity_path(frame: str, signal: str) -> str:
    """The entity path of one DBC signal: ``/bus/<FRAME>/<SIGNAL>``."""
    return f"/bus/{frame}/{signal}"


def _base_period() -> float:
    periods = [p for p in (cycle_time(n) for n in frame_names()) if p]
    return min(periods)


def open_stream(recording_id: str | None = None, *, rrd: str | Path | None = None, spawn: bool = False,
                connect: str | None = None, blueprint: Any = None, app_id: str = APP_ID) -> Any:
    """A Rerun ``RecordingStream`` writing to ``rrd`` and/or streaming to a viewer.

    ``spawn`` starts a local viewer (``rerun`` on the PATH); ``connect`` is a viewer's gRPC URL
    (``rerun+http://HOST:9876/proxy``). ``blueprint`` is sent as the default layout.

    :raises RecorderError: when the file cannot be written or no viewer can be reached.
    """
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    sinks: list[Any] = []
    try:
        if spawn:
            rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        if connect:
            sinks.append(rr.GrpcSink(connect))
        if rrd is not None:
            sinks.append(rr.FileSink(str(rrd)))
        if not sinks:
            raise RecorderError("nothing to record to: give a .rrd file, spawn or connect")
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    except RecorderError:
        raise
    except Exception as exc:  # rerun raises plain RuntimeError/OSError/ValueError for these
        what = "start a Rerun viewer (is `rerun` installed and a display reachable?)" if spawn else (
            f"reach the Rerun viewer at {connect}" if connect else f"write {rrd}")
        raise RecorderError(f"cannot {what}: {exc}") from exc
    return rec


def close_stream(recording: Any, timeout_s: float = 30.0) -> None:
    """Send everything still queued and close the sinks (a ``.rrd`` file gets its footer)."""
    recording.flush(timeout_sec=timeout_s)
    recording.disconnect()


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
        flags = (_EXTENDED if msg.is_extended_id else 0) | (_REMOTE if msg.is_remote_frame else 0) | (
            _ERROR if msg.is_error_frame else 0)
        _RECORD.pack_into(self._buf, self._n * _RECORD.size, msg.timestamp, msg.arbitration_id, flags, msg.dlc,
                          bytes(msg.data[:8]))
        self._n += 1

    def messages(self) -> Iterator[can.Message]:
        """The kept frames as python-can messages, in the order heard."""
        for buf in [*self._full, self._buf]:
            n = self.chunk if buf is not self._buf else self._n
            for stamp, fid, flags, dlc, data in _RECORD.iter_unpack(memoryview(buf)[:n * _RECORD.size]):
                remote = bool(flags & _REMOTE)
                yield can.Message(timestamp=stamp, arbitration_id=fid, is_extended_id=bool(flags & _EXTENDED),
                                  is_remote_frame=remote, is_error_frame=bool(flags & _ERROR), dlc=dlc,
                                  data=None if remote else data[:dlc], check=False)

    def replay(self, recorder: RerunRecorder) -> None:
        """Every kept frame into ``recorder``, in the order heard, then :meth:`RerunRecorder.stop`."""
        for msg in self.messages():
            recorder.on_message_received(msg)
        if self.dropped:
            recorder.note("capture", f"{self.dropped} frames not kept (more than {len(self)} in one run)", "WARN")
        recorder.stop()


@dataclass(slots=True)
class _Column:
    cycle: list[int] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)
    value: list[float] = field(default_factory=list)


class RerunRecorder(can.Listener):
    """Decode every frame with the DBC and log it to a Rerun recording (see the module doc).

    :param recording: a ``rerun.RecordingStream`` (e.g. from :func:`open_stream`).
    :param flush_frames: frames buffered between two columnar sends.
    :param wall_time: log the ``wall_time`` timeline: ``True``, ``False``, or ``None`` (from the
        first ``SIM_CTRL`` that says real time).
    """

    def __init__(self, recording: Any, *, flush_frames: int = 2000, wall_time: bool | None = None) -> None:
        import rerun as rr

        self._rr = rr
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
        """Static names (with units) per signal, so the viewer's legends read ``ALPHA [rad]``."""
        for name in frame_names():
            for sig in frame_info(name).message.signals:
                label = f"{name}.{sig.name}" + (f" [{sig.unit}]" if sig.unit else "")
                self.recording.log(entity_path(name, sig.name), self._rr.SeriesLines(names=label), static=True)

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
        """Send what is buffered and flush the stream (the listener ignores frames afterwards)."""
        if self._stopped:
            return
        self.flush()
        self.recording.flush()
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
                col = columns[sig] = self._buffers[entity_path(name, sig)] = _Column()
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
                            columns=rr.Scalars.columns(scalars=np.asarray(col.value, dtype=np.float64)),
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
