"""The Rerun web viewer screenshot (docs/rerun.md REC-11, REC-18): headless Chromium shows a recording in
the viewer's blueprint, once it is drawn; an empty picture is an error (exit 1), not a screenshot.
Skipped only where Chromium cannot start."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest

from acldt_opt.cli import main
from acldt_opt.record.screenshot import MIN_SERIES_PIXELS, chromium, screenshot, series_pixels
from acldt_opt.record.screenshot import main as screenshot_main

ROOT = Path(__file__).resolve().parent.parent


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
    png = screenshot(rrd, tmp_path / "shot.png")
    img = Image.open(png).convert("L")
    assert img.size == (1600, 1000)
    # the viewer drew its panels and plots (a blank or loading page is one flat colour), and its series
    assert len(set(img.getdata())) > 50
    assert series_pixels(png.read_bytes()) >= MIN_SERIES_PIXELS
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


@pytest.mark.slow
@pytest.mark.skipif(not _chromium_starts(), reason="Chromium cannot start here")
def test_an_empty_picture_is_an_error_and_no_screenshot(tmp_path, capsys):
    """A bus recording's blueprint with nothing to draw (the series declared, no value on any timeline:
    what the viewer shows while it has loaded too little): exit 1, no file."""
    from acldt_opt.record.blueprint import bus_blueprint
    from bus_defs.recorder import RerunRecorder, close_stream, open_stream

    rrd = tmp_path / "empty.rrd"
    rec = open_stream("empty", rrd=rrd, blueprint=bus_blueprint())
    RerunRecorder(rec).stop()
    close_stream(rec)
    out = tmp_path / "shot.png"
    assert screenshot_main([str(rrd), str(out), "--timeout", "20"]) == 1
    assert "the picture is empty" in capsys.readouterr().err and not out.exists()


def test_the_views_of_a_drawn_picture_have_coloured_series_and_a_grey_one_none():
    import io

    from PIL import Image

    drawn = (ROOT / "docs" / "rerun_evaluate_case4.png").read_bytes()
    assert series_pixels(drawn) >= MIN_SERIES_PIXELS
    grey = io.BytesIO()
    Image.new("RGB", (1600, 1000), (30, 30, 32)).save(grey, format="PNG")
    assert series_pixels(grey.getvalue()) == 0
