"""The project's one file transport: messages written whole, read whole or not at all, polled for.

Two protocols run on it between the host and a User-Mode Linux guest, through hostfs (where a host
write is not notified inside the guest, so both sides poll): the shared guest's job folders
(:mod:`acldt_opt.bus_host.uml.agent` in the guest, :mod:`acldt_opt.bus_host.uml.jobs` on the host)
and the bench worker's request folder (:mod:`acldt_opt.bench.worker` in the guest,
:mod:`acldt_opt.bench.bus_evaluator` on the host). Their files and formats are theirs; the
mechanics are here, once:

* :func:`write_atomic` / :func:`post_json`: a temporary file beside the target (same folder, so the
  rename cannot cross file systems; a dot name ``.<name>.<pid>.<random>.tmp`` that folder watchers
  skip and that two writers never share), write, ``fsync`` the file, ``os.replace`` onto the target,
  ``fsync`` the folder (the rename itself is durable). If anything fails before the rename, the
  temporary file is removed and the target is untouched. ``durable=False`` skips both ``fsync``
  calls: still atomic for readers, for files that are worthless after a crash (a heartbeat, a flag,
  terminal input);
* :func:`read_text` / :func:`read_json`: the file's content, or ``None`` while it is not there (or,
  JSON, not whole: nothing yet);
* :func:`wait_json`: poll for a message until it is there, a deadline passes or the caller gives up;
* :class:`Heartbeat`: a JSON status file rewritten on every change and, from a thread of its own,
  every period, with a beat counter; :class:`HeartbeatWatcher`: a writer is alive while what it
  writes (the counter, a file's mtime) keeps changing, judged by this side's monotonic clock only
  (the two sides' clocks are never compared);
* :class:`Flag`: a file whose presence asks something (``stop``, ``halt``, ``cancel``), optionally
  with a short text (the cancel's signal number).

Standard library only and no import of the project: the guest's agent runs as ``python -I agent.py``
(isolated, by path) and loads this file by its path (:func:`importlib.util.spec_from_file_location`);
every other module imports it as ``bus_defs.mailbox`` (:mod:`bus_defs.atomic` re-exports
:func:`write_atomic`).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["Flag", "Heartbeat", "HeartbeatWatcher", "post_json", "read_json", "read_text", "wait_json",
           "write_atomic"]

_UNSEEN = object()


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be opened or synced
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_atomic(path: str | os.PathLike[str], data: bytes | str, *, encoding: str = "utf-8",
                 durable: bool = True, mode: int | None = None) -> None:
    """Replace ``path`` by ``data`` (``str``: encoded with ``encoding``) all at once.

    ``durable``: ``fsync`` the file before the rename and its folder after it (default). ``mode``:
    the new file's permission bits (default: ``0o666`` less the umask, like ``open``); the temporary file
    is created with no more than them, so that a secret is never readable by others, not even briefly
    (the bench key: :func:`bus_defs.keyring.rotate_key`). Raises what
    the writing raised; the old file (if any) is then unchanged and no temporary file is left.
    """
    path = Path(path)
    payload = data.encode(encoding) if isinstance(data, str) else bytes(data)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(tmp, flags, 0o666 if mode is None else mode)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if durable:
        _fsync_folder(path.parent)


def post_json(path: str | os.PathLike[str], message: Any, *, durable: bool = True) -> None:
    """Write ``message`` as JSON to ``path`` whole (:func:`write_atomic`)."""
    write_atomic(path, json.dumps(message), durable=durable)


def read_text(path: str | os.PathLike[str]) -> str | None:
    """The text of ``path``, or ``None`` when there is no such file (yet, or any more)."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        return None


def read_json(path: str | os.PathLike[str]) -> Any | None:
    """The JSON of ``path``, or ``None`` when it is not there or not whole (a writer that bypassed
    :func:`write_atomic`): nothing yet, look again."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    try:
        return json.loads(data.decode("utf-8"))
    except ValueError:  # also UnicodeDecodeError: a character cut in two
        return None


def wait_json(path: str | os.PathLike[str], timeout: float | None, *, poll_s: float,
              until: Callable[[], bool] | None = None) -> Any | None:
    """Poll for the JSON message ``path`` every ``poll_s``; the message, or ``None`` once ``timeout``
    seconds passed (``None``: no deadline) or ``until()`` became true first (checked before each look)."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while until is None or not until():
        message = read_json(path)
        if message is not None:
            return message
        if deadline is not None and time.monotonic() >= deadline:
            return None
        time.sleep(poll_s)
    return None


class Heartbeat:
    """A JSON status file: ``fields``, rewritten (not durably) by every :meth:`beat`; with ``counter``
    (a field name), each beat counts up that field, so a watcher sees it change although nothing else
    did. :meth:`start` beats from a daemon thread every ``period_s`` until :meth:`stop`."""

    def __init__(self, path: str | os.PathLike[str], fields: dict[str, Any] | None = None, *,
                 counter: str | None = "beat") -> None:
        self.path = Path(path)
        self.counter = counter
        self.fields: dict[str, Any] = ({counter: 0} if counter else {}) | dict(fields or {})
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def beat(self, **changes: Any) -> None:
        """Update ``fields`` by ``changes`` (and the counter) and write the file."""
        with self._lock:
            self.fields.update(changes)
            if self.counter:
                self.fields[self.counter] += 1
            post_json(self.path, self.fields, durable=False)  # a heartbeat: worthless after a crash

    def start(self, period_s: float) -> None:
        """Beat every ``period_s`` from a thread of its own (a write that fails ends the thread: the
        watcher then takes the writer for hung, as it should)."""
        def beating() -> None:
            while not self._done.wait(period_s):
                self.beat()

        self._thread = threading.Thread(target=beating, name="heartbeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """End the beating thread (at its next period); :meth:`beat` may still be called."""
        self._done.set()


class HeartbeatWatcher:
    """Judges a writer by change: alive while the value it shows changed within ``timeout`` seconds of
    this side's monotonic clock. ``read`` (optional) fetches the value (a counter, a file's mtime);
    ``initial`` is what the watcher takes as already seen (so that it does not count as a change)."""

    def __init__(self, timeout: float, read: Callable[[], Any] | None = None, *, initial: Any = _UNSEEN) -> None:
        self.timeout, self.read = timeout, read
        self.restart(initial)

    def restart(self, initial: Any = _UNSEEN) -> None:
        """Start judging afresh from now (a writer just started)."""
        self.value, self.changed = initial, time.monotonic()

    def see(self, value: Any) -> float:
        """Note the value the writer shows now; the seconds since it last changed."""
        now = time.monotonic()
        if value != self.value:
            self.value, self.changed = value, now
        return now - self.changed

    def stale(self, value: Any = _UNSEEN, timeout: float | None = None) -> bool:
        """True once the value (given, else ``read()``) has not changed for more than ``timeout``
        (default: the watcher's own)."""
        if value is _UNSEEN:
            if self.read is None:
                raise TypeError("HeartbeatWatcher.stale needs a value or a read function")
            value = self.read()
        return self.see(value) > (self.timeout if timeout is None else timeout)


class Flag:
    """A file whose presence asks something of the other side (``stop``, ``halt``, ``cancel``)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def set(self, text: str = "") -> None:
        """Raise the flag (whole, with ``text``: e.g. a signal number)."""
        write_atomic(self.path, text, durable=False)

    def is_set(self) -> bool:
        return self.path.exists()

    def read(self) -> str | None:
        """The flag's text, or ``None`` while it is not raised."""
        return read_text(self.path)

    def clear(self) -> None:
        self.path.unlink(missing_ok=True)
