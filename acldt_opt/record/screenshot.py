"""A screenshot of a recording in the Rerun web viewer, taken by headless Chromium.

``python -m acldt_opt.record.screenshot FILE.rrd OUT.png [--wait S]`` serves ``FILE.rrd`` with
``rerun --serve-web`` (web viewer and gRPC proxy on free local ports), opens the viewer in headless
Chromium (Debian's ``chromium``; WebGL through SwiftShader) and saves the window as ``OUT.png``.

Chromium's ``--screenshot`` shoots at the page's load event, but the viewer (WebAssembly) draws
long after it: the page Chromium opens is a small wrapper served here, an ``iframe`` with the viewer
plus one image that this server answers only after ``--wait`` seconds, so the load event — and the
shot — comes once the viewer has loaded the recording and drawn its blueprint.
"""

from __future__ import annotations

import argparse
import contextlib
import http.server
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import quote

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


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


@contextlib.contextmanager
def _wrapper_page(viewer_url: str, wait_s: float, size: tuple[int, int]) -> Iterator[int]:
    w, h = size
    page = (f"<!doctype html><html><body style='margin:0;background:#000'>"
            f"<iframe src='{viewer_url}' style='border:0;width:{w}px;height:{h}px'></iframe>"
            f"<img src='/late.gif' style='position:absolute;width:1px;height:1px'></body></html>").encode()
    gif = bytes.fromhex("47494638396101000100800000000000ffffff21f90401000000002c00000000010001000002024401003b")

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            if self.path.startswith("/late"):
                time.sleep(wait_s)
                body, kind = gif, "image/gif"
            else:
                body, kind = page, "text/html"
            self.send_response(200)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield int(server.server_address[1])
    finally:
        server.shutdown()
        server.server_close()


def screenshot(rrd: str | Path, out: str | Path, *, wait_s: float = 25.0, size: tuple[int, int] = (1600, 1000),
               timeout_s: float = 180.0) -> Path:
    """Take the screenshot of ``rrd`` into ``out`` (PNG); raises :class:`ScreenshotError`."""
    exe = chromium()
    if exe is None:
        raise ScreenshotError("no Chromium on the PATH (Debian: apt-get install chromium)")
    rrd, out = Path(rrd).resolve(), Path(out).resolve()
    if not rrd.is_file():
        raise ScreenshotError(f"no recording {rrd}")
    with _rerun_server(rrd) as (web, grpc):
        source = quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        viewer = f"http://127.0.0.1:{web}/?url={source}&renderer=webgl"
        with _wrapper_page(viewer, wait_s, size) as page_port:
            out.unlink(missing_ok=True)
            cmd = [exe, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                   "--hide-scrollbars", f"--window-size={size[0]},{size[1]}", f"--screenshot={out}",
                   f"http://127.0.0.1:{page_port}/"]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
            except subprocess.TimeoutExpired as exc:
                raise ScreenshotError(f"Chromium did not finish within {timeout_s:g} s") from exc
    if not out.is_file() or out.stat().st_size == 0:
        raise ScreenshotError(f"Chromium wrote no screenshot (exit {proc.returncode}): {proc.stderr[-500:]}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m acldt_opt.record.screenshot", description=__doc__.split("\n\n")[0])
    p.add_argument("rrd", help="the recording")
    p.add_argument("out", help="the PNG to write")
    p.add_argument("--wait", type=float, default=25.0, metavar="S", help="seconds the viewer gets to draw (default 25)")
    args = p.parse_args(argv)
    try:
        print(f"wrote {screenshot(args.rrd, args.out, wait_s=args.wait)}")
    except ScreenshotError as exc:
        print(f"screenshot: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
