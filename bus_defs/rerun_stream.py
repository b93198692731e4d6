"""Rerun recording streams and where they go: a ``.rrd`` file, a viewer started here (``--spawn``), a
running viewer (``--connect``), or a server of our own with Rerun's web viewer (``--serve``).

A viewer that is not there is found before anything is recorded, in seconds, and raised as
:class:`ViewerError` (one line): ``--connect`` opens a TCP connection to the URL's port first (Rerun's
own sink would retry in the background and fail only at the final flush, 44–50 s later, with a
traceback); ``--spawn`` needs a display (``DISPLAY``/``WAYLAND_DISPLAY`` on Linux) and a viewer that
listens within :data:`SPAWN_WAIT_S`; ``--serve`` needs its two ports free. A viewer that goes away
while a run records costs the run nothing: Rerun's sink drops what it cannot send, and
:func:`close_stream` returns a warning instead of raising (the ``.rrd`` file is complete either way).

Rerun's own log lines (its Rust logger: reconnect attempts, a failed final flush) are off unless
``RUST_LOG`` says otherwise (:func:`rerun_module`): what went wrong is said once, by the caller.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final
from urllib.parse import quote, urlsplit

from bus_defs.errors import BusDefsError

__all__ = ["APP_ID", "CONNECT_WAIT_S", "RecorderError", "SPAWN_WAIT_S", "Serve", "ViewerError", "close_stream",
           "open_stream", "rerun_module"]

#: The Rerun application id of every recording this project writes.
APP_ID: Final = "acldt_sil"
#: seconds a ``--connect`` viewer gets to accept a TCP connection
CONNECT_WAIT_S: Final = 3.0
#: seconds a ``--spawn`` viewer gets to listen
SPAWN_WAIT_S: Final = 10.0
#: seconds the final flush waits for a viewer (a file or our own server is written at once)
FLUSH_VIEWER_S: Final = 10.0
#: the native viewer's port (Rerun's default)
VIEWER_PORT: Final = 9876


class RecorderError(BusDefsError, RuntimeError):
    """A recording cannot be written or a viewer cannot be reached; the message says why."""


class ViewerError(RecorderError):
    """The viewer asked for is not there (nothing listens at ``--connect``'s URL, no display for
    ``--spawn``, a ``--serve`` port taken): a usage error, found before anything is recorded."""


def rerun_module() -> Any:
    """``rerun``, imported with its Rust logger off unless ``RUST_LOG`` is set (read at its import)."""
    os.environ.setdefault("RUST_LOG", "off")
    import rerun

    return rerun


@dataclass(frozen=True)
class Serve:
    """``--serve``: Rerun's gRPC server (the data) and its web viewer (HTML and WebAssembly only) in
    this process. Port 0 picks a free port (:meth:`resolved`). The web viewer's HTTP server listens
    on every interface (Rerun has no bind option for it); the data only on ``bind``."""

    grpc_port: int = VIEWER_PORT
    web_port: int = 9090
    bind: str = "127.0.0.1"

    @property
    def host(self) -> str:
        """The address a browser on this machine (or at the other end of an SSH forward) uses."""
        return "127.0.0.1" if self.bind in ("0.0.0.0", "127.0.0.1", "::", "localhost") else self.bind

    @property
    def grpc_url(self) -> str:
        """The gRPC URL a viewer connects to (``rerun URL``, or the web viewer's ``?url=``)."""
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def viewer_url(self) -> str:
        """The web viewer's page, already pointed at :attr:`grpc_url`."""
        return f"http://{self.host}:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    def resolved(self) -> Serve:
        """The same with free ports in place of 0 (checked free: :class:`ViewerError` if taken)."""
        grpc = _free_port(self.bind, self.grpc_port, "--grpc-port")
        web = _free_port("0.0.0.0", self.web_port, "--web-port")
        return replace(self, grpc_port=grpc, web_port=web)

    def lines(self) -> list[str]:
        """What a user is told: the page to open, the native viewer's command, the SSH forward."""
        return [f"serving live: open {self.viewer_url}",
                f"  native viewer: rerun {self.grpc_url}",
                f"  over SSH: ssh -L {self.web_port}:127.0.0.1:{self.web_port} "
                f"-L {self.grpc_port}:127.0.0.1:{self.grpc_port} HOST, then open the same page here"]


def _free_port(bind: str, port: int, flag: str) -> int:
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind, port))
        except OSError as exc:
            raise ViewerError(f"cannot serve on {bind}:{port}: {exc.strerror or exc} (another viewer or "
                              f"server there? choose another port with {flag})") from None
        return int(s.getsockname()[1])


def viewer_address(url: str) -> tuple[str, int]:
    """(host, port) of a viewer's gRPC URL (``rerun+http://HOST:PORT/proxy``; a bare port means
    ``127.0.0.1``), as Rerun reads it; :class:`ViewerError` for anything else."""
    if url.isdigit():
        return "127.0.0.1", int(url)
    scheme, _, rest = url.partition("://")
    if scheme not in ("rerun", "rerun+http", "rerun+https") or not rest:
        raise ViewerError(f"--connect {url}: expected a viewer's URL rerun+http://HOST:PORT/proxy")
    parts = urlsplit("http://" + rest)
    try:
        port = parts.port or (443 if scheme == "rerun+https" else VIEWER_PORT)
    except ValueError:
        raise ViewerError(f"--connect {url}: the port is not a number") from None
    if not parts.hostname:
        raise ViewerError(f"--connect {url}: no host")
    return parts.hostname, port


def _listening(host: str, port: int, timeout: float) -> OSError | None:
    """None if something accepts a TCP connection at (host, port) within ``timeout``, else why not."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return exc


def check_connect(url: str, timeout: float = CONNECT_WAIT_S) -> None:
    """:class:`ViewerError` unless a viewer (anything) listens at ``url``'s host and port."""
    host, port = viewer_address(url)
    err = _listening(host, port, timeout)
    if err is not None:
        why = (f"no answer within {timeout:g} s" if isinstance(err, TimeoutError | socket.timeout)
               else (err.strerror or str(err)).lower())
        raise ViewerError(f"no Rerun viewer at {url} ({why}): start one there (`rerun`), or watch from a "
                          "browser with --serve")


def has_display() -> bool:
    """Whether a native viewer could open a window here (Linux: ``DISPLAY`` or ``WAYLAND_DISPLAY``)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_executable() -> str | None:
    """The ``rerun`` viewer: on the PATH, else beside this Python (a virtual environment's ``bin``)."""
    beside = Path(sys.executable).with_name("rerun")
    return shutil.which("rerun") or (str(beside) if beside.is_file() else None)


def spawn_viewer(port: int = VIEWER_PORT, wait_s: float = SPAWN_WAIT_S) -> str:
    """Start Rerun's native viewer listening on ``port`` (Rerun's ``spawn``, which uses a viewer
    already there) and return its URL; :class:`ViewerError` without a display, without ``rerun``, or
    when the viewer does not listen within ``wait_s`` (it exited: no window could open)."""
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _listening("127.0.0.1", port, 0.5) is None:
        return url
    if not has_display():
        raise ViewerError("--spawn: no display here (DISPLAY and WAYLAND_DISPLAY are unset) for a viewer window; "
                          "watch from a browser with --serve instead (docs/rerun.md)")
    exe = rerun_executable()
    if exe is None:
        raise ViewerError("--spawn: the `rerun` viewer is not installed (it comes with rerun-sdk)")
    folder = str(Path(exe).parent)
    if folder not in os.environ.get("PATH", "").split(os.pathsep):  # Rerun's spawn looks on the PATH
        os.environ["PATH"] = folder + os.pathsep + os.environ.get("PATH", "")
    rr = rerun_module()
    try:
        rr.RecordingStream(APP_ID).spawn(port=port, connect=False)
    except Exception as exc:  # rerun raises plain RuntimeError for a viewer it cannot start
        raise ViewerError(f"--spawn: the viewer could not start: {str(exc).splitlines()[0]}") from None
    end = time.monotonic() + wait_s
    while time.monotonic() < end:
        if _listening("127.0.0.1", port, 0.5) is None:
            return url
        time.sleep(0.1)
    raise ViewerError(f"--spawn: the viewer did not listen on port {port} within {wait_s:g} s (could it open a "
                      "window?); watch from a browser with --serve instead")


#: the streams with a remote viewer (their final flush is bounded and may fail without harm)
_REMOTE: dict[int, str] = {}


def open_stream(recording_id: str | None = None, *, rrd: str | Path | None = None, spawn: bool = False,
                connect: str | None = None, serve: Serve | None = None, blueprint: Any = None,
                app_id: str = APP_ID) -> Any:
    """A Rerun ``RecordingStream`` writing to ``rrd`` and/or streaming to a viewer.

    ``spawn`` starts a local viewer (``rerun``); ``connect`` is a viewer's gRPC URL
    (``rerun+http://HOST:9876/proxy``); ``serve`` serves the stream and the web viewer from this
    process (resolve its ports first: :meth:`Serve.resolved`). ``blueprint`` is sent as the default
    layout.

    :raises ViewerError: when the viewer is not there (checked first, within seconds).
    :raises RecorderError: when the file cannot be written.
    """
    if sum(map(bool, (spawn, connect, serve))) > 1:
        raise ViewerError("one live viewer at a time: --spawn, --connect or --serve")
    url = spawn_viewer() if spawn else connect
    if connect:
        check_connect(connect)
    rr = rerun_module()
    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    sinks: list[Any] = []
    try:
        if url:
            sinks.append(rr.GrpcSink(url))
        if serve is not None:
            sinks.append(rr.GrpcServerSink(bind_ip=serve.bind, port=serve.grpc_port))
        if rrd is not None:
            sinks.append(rr.FileSink(str(rrd)))
        if not sinks:
            raise RecorderError("nothing to record to: give a .rrd file, spawn, connect or serve")
        rec.set_sinks(*sinks, default_blueprint=blueprint)
        if serve is not None:
            rr.serve_web_viewer(web_port=serve.web_port, open_browser=False, connect_to=serve.grpc_url)
    except RecorderError:
        raise
    except Exception as exc:  # rerun raises plain RuntimeError/OSError/ValueError for these
        what = (f"stream to the viewer at {url}" if url else f"serve on ports {serve.grpc_port}/{serve.web_port}"
                if serve is not None else f"write {rrd}")
        raise RecorderError(f"cannot {what}: {exc}") from exc
    if url:
        _REMOTE[id(rec)] = url
    return rec


def close_stream(recording: Any, timeout_s: float = 30.0) -> str | None:
    """Send everything still queued and close the sinks (a ``.rrd`` file gets its footer, a server
    of ours stops). A viewer that went away or is too slow does not stop this: what it did not take
    is dropped and the warning is returned (None when everything went)."""
    url = _REMOTE.pop(id(recording), None)
    warning = None
    try:
        recording.flush(timeout_sec=min(timeout_s, FLUSH_VIEWER_S) if url else timeout_s)
    except RuntimeError as exc:
        if url is None:
            raise RecorderError(f"the recording could not be written: {exc}") from exc
        warning = f"the viewer at {url} did not take the whole recording (it went away or is too slow): {exc}"
    recording.disconnect()
    return warning
