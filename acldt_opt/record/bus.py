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

Either way the recording's content is the same (docs/rerun.md, REC-12's test). (A command the CLI
re-executes on the bus records nothing itself: a tap forwards the frames to the recorder of the command
on the host, :mod:`bus_defs.tap` and :mod:`.live`.) With ``model``, the in-process run of the same
design is logged into the recording when it opens (:mod:`.model`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bus_defs.recorder import FrameCapture, RerunRecorder, display_unit
from bus_defs.rerun_stream import RecorderError, Serve, ViewerError, close_stream, open_stream

from ..errors import BenchError, UsageError
from .blueprint import bus_blueprint
from .model import ModelRun
from .signals import LIMIT, bus_colors, bus_widths

__all__ = ["BusRecording", "check_writable", "run_recording"]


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
    :param model: log the in-process run of the same design beside the bench (``acldt sil``).
    """

    def __init__(self, recording_id: str, *, rrd: str | Path | None = None, spawn: bool = False,
                 connect: str | None = None, serve: Serve | None = None, after_run: bool = False,
                 wall_time: bool | None = None, delta_limit_rad: float | None = None,
                 model: ModelRun | None = None) -> None:
        self.recording_id = recording_id
        self.rrd = None if rrd is None else Path(rrd)
        self.spawn, self.connect, self.serve = spawn, connect, serve
        self.after_run = after_run
        self.wall_time = wall_time
        self.delta_limit_rad = delta_limit_rad
        self.model = model
        self.convert_s = 0.0
        #: the model's Max α (degrees) once logged
        self.model_max_alpha_deg: float | None = None
        #: what the viewer did not take (None: everything; see bus_defs.recorder.close_stream)
        self.warning: str | None = None
        self._stream: Any = None
        self._recorder: RerunRecorder | None = None
        self._capture: FrameCapture | None = None
        if self.after_run:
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
    def recorder(self) -> RerunRecorder | None:
        """The recorder (None while the frames are only kept)."""
        return self._recorder

    @property
    def frames(self) -> int:
        """Frames recorded (after :meth:`finish`) or kept so far."""
        if self._recorder is not None:
            return self._recorder.frames
        return len(self._capture) if self._capture is not None else 0

    def _open(self) -> None:
        try:
            self._stream = open_stream(self.recording_id, rrd=self.rrd, spawn=self.spawn, connect=self.connect,
                                       serve=self.serve, blueprint=bus_blueprint())
        except ViewerError as exc:
            raise UsageError(str(exc)) from exc
        except RecorderError as exc:
            raise BenchError(str(exc)) from exc
        if self.delta_limit_rad is not None:
            _limit_lines(self._stream, self.delta_limit_rad)
        if self.model is not None:
            self.model_max_alpha_deg = self.model.log(self._stream)
        self._recorder = RerunRecorder(self._stream, wall_time=self.wall_time, colors=bus_colors(),
                                       widths=bus_widths())

    def finish(self, before_close: Callable[[], None] | None = None) -> dict[str, Any]:
        """Write out the recording (after the run: open the stream and replay the frames first);
        what was recorded: ``frames``, ``events``, ``after_run``, ``convert_s`` (after the run),
        ``not_kept``. ``before_close`` runs once everything is sent, before the stream closes (``--serve``: kept
        served a while)."""
        t0 = time.monotonic()
        if self._capture is not None:
            self._open()
            assert self._recorder is not None
            self._capture.replay(self._recorder)
        assert self._recorder is not None
        self._recorder.stop()
        if before_close is not None:
            before_close()
        self.warning = close_stream(self._stream)
        self.convert_s = time.monotonic() - t0 if self.after_run else 0.0
        return {"frames": self._recorder.frames, "events": self._recorder.events, "after_run": self.after_run,
                "convert_s": round(self.convert_s, 3),
                "not_kept": self._capture.dropped if self._capture is not None else 0}


def run_recording(name: str, mode: str, *, rrd: str | Path | None = None, spawn: bool = False,
                  connect: str | None = None, serve: Serve | None = None, delta_limit_rad: float | None = None,
                  model: ModelRun | None = None) -> BusRecording | None:
    """A bench run's recording in ``mode`` (``lockstep``/``realtime``), or None when it records nothing;
    after the run in real time (REC-12)."""
    if rrd is None and not spawn and not connect and serve is None:
        return None
    return BusRecording(name, rrd=rrd, spawn=spawn, connect=connect, serve=serve, after_run=mode == "realtime",
                        wall_time=mode == "realtime", delta_limit_rad=delta_limit_rad, model=model)


def _limit_lines(stream: Any, limit_rad: float) -> None:
    """The ±limit lines of the δ/δc view, over the 5 s transient (in the recording's degrees)."""
    import rerun as rr

    unit, scale = display_unit("rad")
    lim = limit_rad * scale
    for name, value in (("delta_pos", lim), ("delta_neg", -lim)):
        stream.log(f"/limits/{name}", rr.SeriesLines(names=f"{'+' if value > 0 else '-'}{lim:g} {unit} limit",
                                                     colors=[LIMIT], widths=1.0), static=True)
        rr.send_columns(f"/limits/{name}", indexes=[rr.TimeColumn("sim_time", duration=[0.0, 5.0])],
                        columns=rr.Scalars.columns(scalars=[value, value]), recording=stream)
