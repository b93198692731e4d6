"""One Rerun recording for a command: to a ``.rrd`` file, a spawned viewer, a viewer's URL and/or
served from this process (``--serve``: the web viewer and the gRPC server), closed on exit."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from bus_defs.rerun_stream import RecorderError, Serve, ViewerError, close_stream, open_stream

from ..errors import BenchError, UsageError

Say = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


def open_checked(name: str, *, rrd: str | Path | None = None, spawn: bool = False, connect: str | None = None,
                 serve: Serve | None = None, blueprint: Any = None, say: Say = _quiet) -> Any:
    """:func:`bus_defs.rerun_stream.open_stream` with the command line's errors: a viewer that is not
    there or a file that cannot be written is a :class:`UsageError` (exit 2), a viewer that fails
    otherwise a :class:`BenchError`; ``--serve``'s page is told through ``say``."""
    try:
        rec = open_stream(name, rrd=rrd, spawn=spawn, connect=connect, serve=serve, blueprint=blueprint)
    except ViewerError as exc:
        raise UsageError(str(exc)) from exc
    except RecorderError as exc:
        raise (UsageError if rrd is not None and not (spawn or connect or serve) else BenchError)(str(exc)) from exc
    if serve is not None:
        for line in serve.lines():
            say(line)
    return rec


def keep_serving(serve: Serve | None, seconds: float | None, say: Say = _quiet) -> None:
    """After the command's work: keep a served recording up ``seconds`` (None: until Ctrl-C or
    SIGTERM) so that a browser opened late still gets all of it; nothing without ``serve``."""
    if serve is None or seconds == 0:
        return
    sys.stdout.flush()  # the command's report first (a pipe buffers it)
    say(f"done; still serving at {serve.viewer_url} "
        + (f"for {seconds:g} s" if seconds is not None else "until Ctrl-C"))
    stop = threading.Event()
    old = None
    if threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    end = None if seconds is None else time.monotonic() + seconds
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            stop.wait(0.2 if end is None else max(0.0, min(0.2, end - time.monotonic())))
    except KeyboardInterrupt:
        pass
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


#: served recordings whose command is still printing: kept served and closed by :func:`finish_serving`
_DEFERRED: list[tuple[Any, Serve, float | None, Say]] = []


@contextlib.contextmanager
def recording(name: str, *, rrd: str | Path | None = None, spawn: bool = False, connect: str | None = None,
              serve: Serve | None = None, keep_serving_s: float | None = None, blueprint: Any = None,
              say: Say = _quiet, defer: bool = False) -> Iterator[Any | None]:
    """A ``RecordingStream`` for ``name`` (its recording id), or ``None`` when nothing asks for one;
    on exit kept served (:func:`keep_serving`), flushed and closed (the ``.rrd`` gets its footer).
    ``defer``: a served recording is kept served and closed only by :func:`finish_serving` (the command
    line calls it once the command has printed its report). A viewer that went away costs nothing but
    one line through ``say``."""
    if rrd is None and not spawn and not connect and serve is None:
        yield None
        return
    rec = open_checked(name, rrd=rrd, spawn=spawn, connect=connect, serve=serve, blueprint=blueprint, say=say)
    try:
        yield rec
    except BaseException:
        _close(rec, say)
        raise
    if serve is not None:
        rec.flush(timeout_sec=60.0)  # everything is served (and in the file) before the wait
        if defer:
            _DEFERRED.append((rec, serve, keep_serving_s, say))
            return
        keep_serving(serve, keep_serving_s, say)
    _close(rec, say)


def _close(rec: Any, say: Say) -> None:
    warning = close_stream(rec)
    if warning:
        say(f"warning: {warning}")


def finish_serving() -> None:
    """Keep the deferred served recordings up as asked, then close them (the command line's last step)."""
    while _DEFERRED:
        rec, serve, seconds, say = _DEFERRED.pop(0)
        try:
            keep_serving(serve, seconds, say)
        finally:
            _close(rec, say)
