"""The bus recording of a bench run (``acldt sil --rrd``, ``acldt record``): live, or after the run.

:class:`BusRecording` gives the bus client one listener (:attr:`BusRecording.listener`):

* **live** (lockstep, or ``acldt record`` without ``--defer``): a
  :class:`bus_defs.recorder.RerunRecorder` decoding every frame as it passes and writing/streaming it;
* **after the run** (real time): a :class:`bus_defs.recorder.FrameCapture` that only keeps the
  frames; no Rerun stream (and none of its threads) exists until :meth:`BusRecording.finish`, which
  opens the stream and replays the frames through the same recorder. In the one-CPU guest every
  process shares the CPU with the nodes, and decoding 17 frames a cycle there took the CPU the nodes
  needed at their deadlines (docs/rerun.md, REC-12); a viewer (``--spawn``/``--connect``) then gets
  the recording when the run is over.

Either way the recording's content is the same (docs/rerun.md, REC-12's test).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from bus_defs.recorder import FrameCapture, RecorderError, RerunRecorder, close_stream, open_stream

from ..errors import BenchError
from .blueprint import bus_blueprint

__all__ = ["BusRecording", "check_writable"]


def check_writable(path: Path | None) -> None:
    """Fail now, not after the run, if ``path`` cannot be written (the folder is checked by the CLI)."""
    if path is None:
        return
    existed = path.exists()
    try:
        with open(path, "ab"):
            pass
    except OSError as exc:
        raise BenchError(f"cannot write {path}: {exc.strerror or exc}") from exc
    if not existed:
        path.unlink()


class BusRecording:
    """One bench run's bus recording (see the module doc).

    :param recording_id: the Rerun recording id.
    :param after_run: keep the frames and record them in :meth:`finish` (real time), else live.
    :param wall_time: the recorder's ``wall_time`` timeline (``None``: from the first real-time SIM_CTRL).
    :param delta_limit_rad: also log the ±δ limit lines of the δ/δc view (``acldt sil``).
    """

    def __init__(self, recording_id: str, *, rrd: str | Path | None = None, spawn: bool = False,
                 connect: str | None = None, after_run: bool = False, wall_time: bool | None = None,
                 delta_limit_rad: float | None = None) -> None:
        self.recording_id = recording_id
        self.rrd = None if rrd is None else Path(rrd)
        self.spawn, self.connect = spawn, connect
        self.after_run = after_run
        self.wall_time = wall_time
        self.delta_limit_rad = delta_limit_rad
        self.convert_s = 0.0
        self._stream: Any = None
        self._recorder: RerunRecorder | None = None
        self._capture: FrameCapture | None = None
        if after_run:
            check_writable(self.rrd)
            self._capture = FrameCapture()
        else:
            self._open()

    @property
    def listener(self) -> FrameCapture | RerunRecorder:
        """What the bus client calls with every frame it receives and sends."""
        listener = self._capture if self._capture is not None else self._recorder
        assert listener is not None
        return listener

    @property
    def frames(self) -> int:
        """Frames recorded (after :meth:`finish`) or kept so far."""
        if self._recorder is not None:
            return self._recorder.frames
        return len(self._capture) if self._capture is not None else 0

    def _open(self) -> None:
        try:
            self._stream = open_stream(self.recording_id, rrd=self.rrd, spawn=self.spawn, connect=self.connect,
                                       blueprint=bus_blueprint())
        except RecorderError as exc:
            raise BenchError(str(exc)) from exc
        if self.delta_limit_rad is not None:
            _limit_lines(self._stream, self.delta_limit_rad)
        self._recorder = RerunRecorder(self._stream, wall_time=self.wall_time)

    def finish(self) -> dict[str, Any]:
        """Write out the recording (after the run: open the stream and replay the frames first);
        what was recorded: ``frames``, ``events``, ``after_run``, ``convert_s`` (after the run)."""
        t0 = time.monotonic()
        if self._capture is not None:
            self._open()
            assert self._recorder is not None
            self._capture.replay(self._recorder)
        assert self._recorder is not None
        self._recorder.stop()
        close_stream(self._stream)
        self.convert_s = time.monotonic() - t0 if self.after_run else 0.0
        return {"frames": self._recorder.frames, "events": self._recorder.events, "after_run": self.after_run,
                "convert_s": round(self.convert_s, 3),
                "not_kept": self._capture.dropped if self._capture is not None else 0}


def _limit_lines(stream: Any, limit_rad: float) -> None:
    """The ±limit lines of the δ/δc view, over the 5 s transient."""
    import rerun as rr

    for name, value in (("delta_pos", limit_rad), ("delta_neg", -limit_rad)):
        stream.log(f"/limits/{name}", rr.SeriesLines(names=f"{'+' if value > 0 else '-'}limit [rad]",
                                                     colors=[200, 40, 40]), static=True)
        rr.send_columns(f"/limits/{name}", indexes=[rr.TimeColumn("sim_time", duration=[0.0, 5.0])],
                        columns=rr.Scalars.columns(scalars=[value, value]), recording=stream)
