"""A screenshot of a recording in the Rerun web viewer, taken by headless Chromium.

``python -m acldt_opt.record.screenshot FILE.rrd OUT.png [--timeout S]`` compacts ``FILE.rrd``
(``rerun rrd optimize``: the same data in fewer, larger chunks, which the viewer loads in half the
time), serves it with ``rerun --serve-web`` (web viewer and gRPC proxy on free local ports), opens the
viewer in headless Chromium (Debian's ``chromium``; WebGL through SwiftShader) and saves the window as
``OUT.png`` once the viewer has drawn the whole recording.

When that is cannot be known from outside the viewer (WebAssembly, drawing long after the page's
load event, and on this machine loading a bus recording for a minute): Chromium is driven over its
DevTools protocol (:class:`_DevTools`, a minimal WebSocket client), and the window is captured every
:data:`EVERY_S` until three captures in a row are the same (the data are in and drawn) and the views hold
a drawn series: at least :data:`MIN_SERIES_PIXELS` coloured pixels in the views' area (the viewer's own
panels are grey but for a few accents). A picture that never gets there is an error (exit 1), not a
file: an empty picture (a viewer that said "no timeline sim_time", or was still loading) is not a
screenshot of the recording.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import http.client
import io
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final
from urllib.parse import quote, urlsplit

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
#: seconds between two captures of the window
EVERY_S: Final = 4.0
#: coloured pixels (max - min channel > :data:`CHROMA`) the views' area needs to count as drawn: an
#: evaluate recording's six views have about 10 000, the viewer's empty views none
MIN_SERIES_PIXELS: Final = 3000
CHROMA: Final = 60
#: the views' area of the window (fractions of width and height): right of the blueprint panel, left
#: of the selection panel, below the top bar and the tab bar, above the time panel
VIEWS: Final = (0.13, 0.07, 0.81, 0.84)
#: pixels of a capture (outside the top bar, whose latency figure ticks) that may change between two
#: captures of a settled picture
SETTLED_FRACTION: Final = 0.001
#: captures in a row that must equal the one before (the viewer loads in bursts)
SETTLED_CAPTURES: Final = 2


class ScreenshotError(RuntimeError):
    """The screenshot cannot be taken (no Chromium, no rerun, the viewer did not come up)."""


def chromium() -> str | None:
    """The Chromium executable on the PATH, or ``None``."""
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return
        time.sleep(0.1)
    raise ScreenshotError(f"the Rerun web viewer did not listen on port {port} within {timeout:g} s")


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc), deepest last."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _signal_group(proc: subprocess.Popen, sig: int, family: list[int] | None = None) -> None:
    """``sig`` to ``proc``'s process group and to every descendant (the viewer may leave the group)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)
    for pid in family or []:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, sig)


@contextlib.contextmanager
def _rerun_server(rrd: Path) -> Iterator[tuple[int, int]]:
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        raise ScreenshotError("the `rerun` command (rerun-sdk) is not installed")
    web, grpc = _free_port(), _free_port()
    proc = subprocess.Popen([exe, "--serve-web", "--web-viewer-port", str(web), "--port", str(grpc), str(rrd)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_port(web, 30.0)
        _wait_port(grpc, 30.0)
        yield web, grpc
    finally:
        # `rerun` is a launcher script whose web viewer runs as its child: stop the launcher, its
        # process group and every descendant found before it goes (they would outlive it otherwise)
        family = _descendants(proc.pid)
        _signal_group(proc, signal.SIGTERM, family)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
        time.sleep(0.2)
        _signal_group(proc, signal.SIGKILL, family)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=5)


class _DevTools:
    """Just enough of a WebSocket client (RFC 6455, text frames) for Chromium's DevTools protocol."""

    def __init__(self, url: str, timeout: float = 60.0) -> None:
        parts = urlsplit(url)
        self.sock = socket.create_connection((parts.hostname, parts.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {parts.path} HTTP/1.1\r\nHost: {parts.hostname}:{parts.port}\r\n"
                           f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ScreenshotError("Chromium's DevTools closed the connection")
            head += chunk
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ScreenshotError(f"Chromium's DevTools refused the connection: {head[:200]!r}")
        self._next = 0

    def _exact(self, n: int) -> bytes:
        out = bytearray()
        while len(out) < n:
            chunk = self.sock.recv(n - len(out))
            if not chunk:
                raise ScreenshotError("Chromium's DevTools closed the connection")
            out += chunk
        return bytes(out)

    def _send(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        head = bytes([0x80 | opcode]) + (bytes([0x80 | n]) if n < 126 else struct.pack("!BH", 0x80 | 126, n)
                                         if n < 1 << 16 else struct.pack("!BQ", 0x80 | 127, n))
        mask = os.urandom(4)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def _message(self) -> bytes:
        data = b""
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack("!H", self._exact(2))
            elif n == 127:
                (n,) = struct.unpack("!Q", self._exact(8))
            payload = self._exact(n)
            opcode = b0 & 0x0F
            if opcode == 8:
                raise ScreenshotError("Chromium's DevTools closed the connection")
            if opcode == 9:
                self._send(10, payload)
                continue
            data += payload
            if b0 & 0x80:
                return data

    def call(self, method: str, **params: Any) -> dict:
        """One command; its result (the events in between are skipped)."""
        self._next += 1
        self._send(1, json.dumps({"id": self._next, "method": method, "params": params}).encode())
        while True:
            msg = json.loads(self._message())
            if msg.get("id") == self._next:
                if "error" in msg:
                    raise ScreenshotError(f"DevTools {method}: {msg['error']}")
                return msg.get("result", {})

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


@contextlib.contextmanager
def _browser(exe: str, size: tuple[int, int]) -> Iterator[_DevTools]:
    """Headless Chromium (a profile of its own) with its DevTools, on its first page."""
    profile = tempfile.mkdtemp(prefix="acldt-chromium-")
    proc = subprocess.Popen([exe, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                             "--enable-unsafe-swiftshader", "--hide-scrollbars", f"--window-size={size[0]},{size[1]}",
                             "--remote-debugging-port=0", f"--user-data-dir={profile}", "about:blank"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    tools = None
    try:
        port, seen = None, []
        end = time.monotonic() + 60
        while port is None and time.monotonic() < end:
            line = proc.stderr.readline() if proc.stderr else ""
            if not line and proc.poll() is not None:
                raise ScreenshotError(f"Chromium exited at once: {''.join(seen)[-500:]}")
            seen.append(line)
            m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            port = int(m.group(1)) if m else None
        if port is None:
            raise ScreenshotError("Chromium's DevTools did not start within 60 s")
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        conn.request("GET", "/json/list")
        pages = [t for t in json.loads(conn.getresponse().read()) if t.get("type") == "page"]
        if not pages:
            raise ScreenshotError("Chromium opened no page")
        tools = _DevTools(pages[0]["webSocketDebuggerUrl"])
        yield tools
    finally:
        if tools is not None:
            tools.close()
        family = _descendants(proc.pid)
        _signal_group(proc, signal.SIGTERM, family)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)
        _signal_group(proc, signal.SIGKILL, family)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=5)
        shutil.rmtree(profile, ignore_errors=True)


def series_pixels(png: bytes) -> int:
    """Coloured pixels in the views' area of a capture (:data:`VIEWS`, :data:`CHROMA`): the drawn series."""
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)
    h, w, _ = img.shape
    x0, y0, x1, y1 = VIEWS
    views = img[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
    return int(((views.max(axis=2) - views.min(axis=2)) > CHROMA).sum())


def _changed(a: bytes, b: bytes) -> float:
    """The fraction of pixels (below the top bar) that differ between two captures."""
    import numpy as np
    from PIL import Image

    x, y = (np.asarray(Image.open(io.BytesIO(p)).convert("RGB")) for p in (a, b))
    if x.shape != y.shape:
        return 1.0
    top = int(VIEWS[1] * x.shape[0])
    return float((x[top:] != y[top:]).any(axis=2).mean())


def _optimized(rrd: Path, folder: Path) -> Path:
    """``rrd`` compacted by ``rerun rrd optimize`` into ``folder`` (``rrd`` itself where that fails)."""
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    out = folder / rrd.name
    try:
        done = subprocess.run([exe, "rrd", "optimize", str(rrd), "-o", str(out)], capture_output=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired):
        return rrd
    return out if done.returncode == 0 and out.is_file() else rrd


def screenshot(rrd: str | Path, out: str | Path, *, timeout_s: float = 240.0, size: tuple[int, int] = (1600, 1000),
               every_s: float = EVERY_S) -> Path:
    """Take the screenshot of ``rrd`` into ``out`` (PNG) once the viewer has drawn it (module doc);
    raises :class:`ScreenshotError`, also when the picture stays empty for ``timeout_s``."""
    exe = chromium()
    if exe is None:
        raise ScreenshotError("no Chromium on the PATH (Debian: apt-get install chromium)")
    rrd, out = Path(rrd).resolve(), Path(out).resolve()
    if not rrd.is_file():
        raise ScreenshotError(f"no recording {rrd}")
    with tempfile.TemporaryDirectory(prefix="acldt-shot-") as tmp, _rerun_server(_optimized(rrd, Path(tmp))) as (
            web, grpc), _browser(exe, size) as tools:
        source = quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        tools.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1,
                   mobile=False)
        tools.call("Page.navigate", url=f"http://127.0.0.1:{web}/?url={source}&renderer=webgl")
        last, drawn, same = None, 0, 0
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            time.sleep(every_s)
            shot = base64.b64decode(tools.call("Page.captureScreenshot", format="png")["data"])
            drawn = series_pixels(shot)
            same = same + 1 if last is not None and _changed(last, shot) <= SETTLED_FRACTION else 0
            if drawn >= MIN_SERIES_PIXELS and same >= SETTLED_CAPTURES:
                out.write_bytes(shot)
                return out
            last = shot
    raise ScreenshotError(f"the picture is empty or still changing after {timeout_s:g} s ({drawn} coloured pixels in "
                          f"the views, {MIN_SERIES_PIXELS} needed): the viewer did not draw the recording; no "
                          f"screenshot written")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.record.screenshot", description=__doc__.split("\n\n")[0])
    p.add_argument("rrd", help="the recording")
    p.add_argument("out", help="the PNG to write")
    p.add_argument("--timeout", type=float, default=240.0, metavar="S",
                   help="seconds the viewer gets to load and draw the recording (default 240)")
    args = p.parse_args(argv)
    try:
        print(f"wrote {screenshot(args.rrd, args.out, timeout_s=args.timeout)}")
    except ScreenshotError as exc:
        print(f"screenshot: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
