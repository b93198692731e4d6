"""One Rerun recording for a command: to a ``.rrd`` file, a spawned viewer and/or a viewer's URL."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bus_defs.recorder import RecorderError, close_stream, open_stream

from ..errors import BenchError, UsageError


@contextlib.contextmanager
def recording(name: str, *, rrd: str | Path | None = None, spawn: bool = False, connect: str | None = None,
              blueprint: Any = None) -> Iterator[Any | None]:
    """A ``RecordingStream`` for ``name`` (its recording id), or ``None`` when nothing asks for one;
    flushed and closed on exit (the ``.rrd`` gets its footer)."""
    if rrd is None and not spawn and not connect:
        yield None
        return
    try:
        rec = open_stream(name, rrd=rrd, spawn=spawn, connect=connect, blueprint=blueprint)
    except RecorderError as exc:
        raise (UsageError if rrd is not None and not (spawn or connect) else BenchError)(str(exc)) from exc
    try:
        yield rec
    finally:
        close_stream(rec)
