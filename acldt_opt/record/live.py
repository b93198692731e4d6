"""A bench's bus recording made on this host while the bench runs where the bus is (the User-Mode
Linux guest, which has no network, or a native vcan child process): live to a viewer, ``--serve``d,
and/or into a ``.rrd`` file.

The command that the CLI re-executes on the bus records nothing: given ``--forward-frames FILE`` it
starts a tap beside the nodes (:mod:`bus_defs.tap`: a socket of its own, one ``recvmmsg`` and one
``writev`` every 0.1 s into a file on the host's file system, which the guest's root is) and its own
clients keep their kernel filters. :class:`HostRecording` follows the file as it grows
(:class:`bus_defs.tap.FrameTail`), decodes every frame with the same
:class:`bus_defs.recorder.RerunRecorder` and sends it on every :data:`SEND_S`. So no decoding, no Rerun
stream and none of its threads run beside the nodes (REC-14).
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

from bus_defs.rerun_stream import Serve
from bus_defs.tap import FrameTail

from .bus import BusRecording
from .model import ModelRun
from .session import keep_serving

__all__ = ["FORWARD_FLAG", "HostRecording", "SEND_S"]

#: the hidden option of ``sil``/``record``/``measure`` that names the file to forward the frames to
FORWARD_FLAG: Final = "--forward-frames"
#: seconds between two sends of the decoded frames to the stream (a live viewer's latency, with the
#: forwarder's 0.1 s and the follower's poll)
SEND_S: Final = 0.2
#: seconds between two looks at the file when nothing new was there
POLL_S: Final = 0.05


def _forward_dir() -> Path:
    """A folder on the host that the guest sees too (its root is the host's ``/``; the guest's
    ``/dev``, ``/proc``, ``/sys`` are its own): the temporary folder, else the working folder."""
    tmp = Path(tempfile.gettempdir()).resolve()
    return Path.cwd() if tmp.parts[1:2] in (("dev",), ("proc",), ("sys",)) else tmp


class HostRecording:
    """One bench run's bus recording, made here from the frames the bench forwards (module doc).

    Open it before the bench starts (a viewer that is not there is an error before a guest boots),
    pass :meth:`argv` to the command on the bus, :meth:`start`, and :meth:`finish` once it returns
    (or run the command inside ``with`` it: the summary is told through ``say``).
    """

    def __init__(self, recording_id: str, *, rrd: str | Path | None = None, spawn: bool = False,
                 connect: str | None = None, serve: Serve | None = None, keep_serving_s: float | None = None,
                 wall_time: bool | None = None, model: ModelRun | None = None,
                 say: Callable[[str], None] = lambda _: None) -> None:
        self.say = say
        self.serve = serve
        self.keep_serving_s = keep_serving_s
        self.rrd = rrd
        self.dir = Path(tempfile.mkdtemp(prefix="acldt-frames-", dir=_forward_dir()))
        self.path = self.dir / "frames.bin"
        self.path.write_bytes(b"")
        try:
            self.bus = BusRecording(recording_id, rrd=rrd, spawn=spawn, connect=connect, serve=serve,
                                    wall_time=wall_time, model=model,
                                    delta_limit_rad=model.delta_limit_rad() if model is not None else None)
        except BaseException:
            shutil.rmtree(self.dir, ignore_errors=True)
            raise
        if serve is not None:
            for line in serve.lines():
                say(line)
        self._tail = FrameTail(self.path)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._follow, name="acldt-host-recorder", daemon=True)
        #: frames decoded while the bench ran (live), and in all
        self.live_frames = 0
        self._lags: list[float] = []
        self._error: BaseException | None = None

    def argv(self) -> list[str]:
        """What the command on the bus is given instead of the recording options."""
        return [FORWARD_FLAG, str(self.path)]

    def start(self) -> HostRecording:
        """Follow the file in a thread of this process."""
        self._thread.start()
        return self

    def _take(self) -> int:
        recorder = self.bus.recorder
        assert recorder is not None
        frames = self._tail.read()
        for msg in frames:
            recorder.on_message_received(msg)
        received = [m.timestamp for m in frames if m.timestamp > 1e9]  # the bench's receive times (sent: 0)
        if received:  # how late the oldest frame of the batch is decoded here (the guest's clock is the host's)
            self._lags.append(time.time() - min(received))
        return len(frames)

    def _follow(self) -> None:
        recorder = self.bus.recorder
        assert recorder is not None
        sent = time.monotonic()
        try:
            while not self._stop.is_set():
                n = self._take()
                self.live_frames += n
                if time.monotonic() - sent >= SEND_S:
                    recorder.flush()
                    sent = time.monotonic()
                if not n:
                    self._stop.wait(POLL_S)
        except BaseException as exc:  # reported by finish(): a recorder that fails must not hang the run
            self._error = exc

    def finish(self) -> dict[str, Any]:
        """Take what is left of the file, write out the recording (kept served first: ``--serve``)
        and remove the file; what was recorded (:meth:`BusRecording.finish`'s, with ``live_frames``)."""
        self._stop.set()
        if self._thread.ident is not None:  # started
            self._thread.join()
        try:
            if self._error is not None:
                raise self._error
            self._take()
            self._tail.close()
            summary = self.bus.finish(before_close=lambda: keep_serving(self.serve, self.keep_serving_s, self.say))
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)
        if self.bus.warning:
            self.say(f"warning: {self.bus.warning}")
        lags = sorted(self._lags)
        lag = {"p50": round(lags[len(lags) // 2], 3), "max": round(lags[-1], 3)} if lags else None
        return {**summary, "live_frames": self.live_frames, "lag_s": lag, "on_host": True}

    def __enter__(self) -> HostRecording:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.say(self.describe(self.finish()))

    def describe(self, summary: dict[str, Any]) -> str:
        """One line: what was recorded here, how much of it while the bench ran, and where it went."""
        lag = summary.get("lag_s")
        return (f"recorded on the host: {summary['frames']} frames ({summary['live_frames']} live, while the bench "
                f"ran" + (f"; decoded here {lag['p50']:.2f} s after the bench received them, at most {lag['max']:.2f}"
                          if lag else "") + f"), {summary['events']} events" + (f" -> {self.rrd}" if self.rrd else ""))
