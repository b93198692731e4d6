"""The Rerun web viewer screenshot (docs/rerun.md REC-11): headless Chromium shows a recording in the
viewer's blueprint. Skipped only where Chromium cannot start."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest

from acldt_opt.cli import main
from acldt_opt.record.screenshot import chromium, screenshot


def _chromium_starts() -> bool:
    exe = chromium()
    if exe is None:
        return False
    try:
        return subprocess.run([exe, "--headless=new", "--no-sandbox", "--dump-dom", "about:blank"],
                              capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.slow
@pytest.mark.skipif(not _chromium_starts(), reason="Chromium cannot start here")
def test_screenshot_of_an_evaluate_recording_in_the_web_viewer(tmp_path):
    from PIL import Image

    rrd = tmp_path / "eval4.rrd"
    assert main(["evaluate", "--case", "4", "--point", "final", "--rrd", str(rrd)]) == 0
    png = screenshot(rrd, tmp_path / "shot.png", wait_s=25.0)
    img = Image.open(png).convert("L")
    assert img.size == (1600, 1000)
    # the viewer drew its panels and plots (a blank or loading page is one flat colour)
    assert len(set(img.getdata())) > 50
    # and its web server is gone (the rerun launcher's viewer child once outlived it)
    time.sleep(0.5)
    left = [p for p in Path("/proc").glob("[0-9]*/cmdline")
            if str(rrd).encode() in _read(p) and b"--serve-web" in _read(p)]
    assert left == []


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError:
        return b""
