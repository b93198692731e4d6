"""Tests of acldt_opt.bus_host.vcan: a command runs where a vcan bus exists (host kernel or UML guest).

Tests marked ``vcan`` run real commands on a real SocketCAN bus; on a host kernel without CAN
each boots a User-Mode Linux guest (about 2 s).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest
from conftest import default_sigint
from uml_procs import live_guests, wait_until

from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.vcan import EXIT_TIMEOUT, VcanError, run_on_vcan
from acldt_opt.cli.vcan import vcan_main

BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()
needs_bus = pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")


def _our_guests(owner: int | None = None) -> list[int]:
    """PIDs of live (non-zombie) linux.uml processes started by process ``owner`` (default: us)."""
    return live_guests(f"umid=bus_defs-{os.getpid() if owner is None else owner}-".encode())


def _wait_until(predicate, seconds: float = 5.0) -> bool:
    return wait_until(predicate, seconds)


# ---------------------------------------------------------------------------------------------
# Commands on the bus (boot a guest where the host has no vcan)
# ---------------------------------------------------------------------------------------------


@pytest.mark.vcan
@needs_bus
def test_exit_status_stdout_and_stderr_come_back(capfd: pytest.CaptureFixture[str]) -> None:
    rc = run_on_vcan(["sh", "-c", "echo hello from the bus; echo to-stderr >&2; exit 7"])
    out, err = capfd.readouterr()
    assert rc == 7
    assert out == "hello from the bus\n"  # nothing else: no boot log, no \r from the console
    assert "to-stderr\n" in err


@pytest.mark.vcan
@needs_bus
def test_exactly_one_log_line_says_which_path(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG, logger="acldt_opt.bus_host.vcan")
    assert run_on_vcan(["true"]) == 0
    records = [r for r in caplog.records if r.name == "acldt_opt.bus_host.vcan"]
    assert len(records) == 1, [r.getMessage() for r in records]
    assert records[0].levelno == logging.INFO
    message = records[0].getMessage()
    if vcan.native_vcan_available("vcan0"):
        assert "native" in message
    else:
        assert "User-Mode Linux guest (linux.uml " in message


@pytest.mark.vcan
@needs_bus
def test_python_can_frame_between_two_sockets(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    script = tmp_path / "roundtrip.py"
    script.write_text(
        textwrap.dedent(
            """
            import logging, sys
            import can
            tx = can.Bus(interface="socketcan", channel="vcan0")
            rx = can.Bus(interface="socketcan", channel="vcan0")
            tx.send(can.Message(arbitration_id=0x321, data=bytes([1, 2, 3, 4]), is_extended_id=False))
            msg = rx.recv(timeout=2.0)
            assert msg is not None, "no frame received"
            print(f"{msg.arbitration_id:03X}#{msg.data.hex().upper()} on {msg.channel}")
            tx.shutdown()
            rx.shutdown()

            # A bus command started from here (e.g. acldt inside the guest) runs on this bus,
            # without a second guest and without a second INFO line.
            from acldt_opt.bus_host.vcan import run_on_vcan
            lines = []
            handler = logging.Handler()
            handler.emit = lambda record: lines.append((record.levelno, record.getMessage()))
            logging.getLogger("acldt_opt.bus_host.vcan").addHandler(handler)
            logging.getLogger("acldt_opt.bus_host.vcan").setLevel(logging.DEBUG)
            rc = run_on_vcan(["sh", "-c", "exit 5"])
            print("nested", rc, [level for level, _ in lines], "native" in lines[0][1])
            """
        )
    )
    rc = run_on_vcan([sys.executable, str(script)], cwd=tmp_path, timeout=60)
    out, err = capfd.readouterr()
    assert rc == 0, err
    first, nested = out.strip().splitlines()
    assert first == "321#01020304 on vcan0"
    if not vcan.native_vcan_available("vcan0"):  # the script ran in a guest: nested call is native, quiet
        assert nested == f"nested 5 [{logging.DEBUG}] True"


@pytest.mark.vcan
@needs_bus
def test_terminal_is_handed_to_the_guest_and_restored() -> None:
    import pty
    import select

    code = (
        "import fcntl, sys, termios\n"
        "from acldt_opt.bus_host.vcan import run_on_vcan\n"
        "attrs, flags = termios.tcgetattr(0), fcntl.fcntl(1, fcntl.F_GETFL)\n"
        "rc = run_on_vcan(['sh', '-c', 'test -t 0 && test -t 1 && echo on-a-tty; exit 4'])\n"
        "same = termios.tcgetattr(0) == attrs and fcntl.fcntl(1, fcntl.F_GETFL) == flags\n"
        "print('rc', rc, 'restored', same)\n"
    )
    pid, fd = pty.fork()
    if pid == 0:  # child: a session with the pty as its terminal
        os.execv(sys.executable, [sys.executable, "-c", code])
    output = b""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.5)
        if not ready:
            continue
        try:
            chunk = os.read(fd, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not chunk:
            break
        output += chunk
    _, status = os.waitpid(pid, 0)
    os.close(fd)
    text = output.decode(errors="replace")
    assert os.waitstatus_to_exitcode(status) == 0, text
    assert "on-a-tty" in text
    assert "rc 4 restored True" in text


@pytest.mark.vcan
@needs_bus
def test_candump_and_cansend_through_the_cli(tmp_path: Path) -> None:
    if not (shutil.which("candump") and shutil.which("cansend")):
        pytest.skip("can-utils not installed")
    # candump must have its socket open before the frame is sent: resend until it has one frame.
    script = (
        "candump -L -n 1 vcan0 > dump.log & pid=$!; i=0; "
        "while kill -0 $pid 2>/dev/null && [ $i -lt 100 ]; do cansend vcan0 123#DEADBEEF; sleep 0.05; "
        "i=$((i+1)); done; wait $pid"
    )
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        rc = vcan_main(["shell", "--timeout", "60", "--", "sh", "-c", script])
    finally:
        os.chdir(cwd)
    assert rc == 0
    line = (tmp_path / "dump.log").read_text().strip()
    assert line.endswith("vcan0 123#DEADBEEF"), line


@pytest.mark.vcan
@needs_bus
def test_environment_and_working_folder_arrive(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "a folder with 'quotes' and spaces"
    folder.mkdir()
    env = {
        "PATH": os.environ["PATH"],
        "BUS_DEFS_TEST_VALUE": "a b 'c' \"d\" $HOME `x` \\ ;\nsecond line",
        "EMPTY": "",
    }
    rc = run_on_vcan(["sh", "-c", "pwd > where.txt; cat /proc/sys/kernel/sched_rt_runtime_us > rt.txt; exec env -0"],
                     cwd=folder, env=env)
    out, _ = capfd.readouterr()
    assert rc == 0
    assert (folder / "where.txt").read_text() == f"{folder}\n"
    # the guest does not throttle its real-time tasks: its tick-counting clock books a node a whole
    # 10 ms tick a wake-up, and the throttle then stopped real-time runs 50-70 ms a second (TIME-13)
    assert (folder / "rt.txt").read_text() == "-1\n" or vcan.native_vcan_available("vcan0")  # native: the host's own
    got = dict(item.split("=", 1) for item in out.split("\0") if item)
    for key, value in env.items():
        assert got.get(key) == value, key
    # nothing leaks in from the guest's init or the host; the guest marker and sh's PWD are expected
    assert set(got) - set(env) <= {"PWD", "BUS_DEFS_VCAN_GUEST"}


@pytest.mark.vcan
@needs_bus
def test_timeout_kills_promptly_and_leaves_nothing_behind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    private_tmp = tmp_path / "tmp"
    private_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(private_tmp))  # where the guest's folder goes
    start = time.monotonic()
    rc = run_on_vcan(["sleep", "60"], timeout=3)
    elapsed = time.monotonic() - start
    assert rc == EXIT_TIMEOUT
    assert elapsed < 3 + 3
    assert any("did not finish within 3 s" in r.getMessage() for r in caplog.records)
    assert _wait_until(lambda: not _our_guests()), _our_guests()
    assert list(private_tmp.iterdir()) == []


@pytest.mark.vcan
@needs_bus
def test_sigkill_of_the_launcher_leaves_no_guest_and_no_folder(tmp_path: Path) -> None:
    """VCAN-11: the launcher SIGKILLed while its guest runs: its reaper kills the guest and removes
    the temporary folder (the issue: 7 linux.uml left running, 13 s later)."""
    private_tmp = tmp_path / "tmp"
    private_tmp.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "acldt_opt.cli", "vcan", "shell", "--", "sh", "-c", "echo started; sleep 120"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        env={**os.environ, "TMPDIR": str(private_tmp), "BUS_DEFS_VCAN": "uml"},
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "started\n"
        assert _our_guests(proc.pid), "a guest runs"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    assert _wait_until(lambda: not _our_guests(proc.pid), 15), _our_guests(proc.pid)
    assert _wait_until(lambda: list(private_tmp.iterdir()) == [], 15), list(private_tmp.iterdir())



@pytest.mark.vcan
@needs_bus
def test_ctrl_c_stops_the_guest(tmp_path: Path) -> None:
    private_tmp = tmp_path / "tmp"
    private_tmp.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "acldt_opt.cli", "vcan", "shell", "--", "sh", "-c", "echo started; sleep 60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "TMPDIR": str(private_tmp)},
        preexec_fn=default_sigint,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "started\n"  # the command runs (in the guest, if any)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)  # (a guest's shutdown took over 15 s in a clean CI run on a slow disk)
    finally:
        proc.kill()
    assert proc.returncode in (130, -signal.SIGINT), err
    assert "Traceback" not in err
    assert _wait_until(lambda: not _our_guests(proc.pid)), _our_guests(proc.pid)
    assert list(private_tmp.iterdir()) == []


@pytest.mark.vcan
@needs_bus
def test_up_and_status(capsys: pytest.CaptureFixture[str]) -> None:
    """Natively `up` creates the link; under UML it starts the shared guest (test_vcan_bench.py)."""
    assert vcan_main(["status"]) == 0
    status = capsys.readouterr().out
    assert "native SocketCAN" in status or "User-Mode Linux guest (linux.uml" in status
    if "native SocketCAN" in status:
        assert vcan_main(["up"]) == 0
        assert "vcan0 is up" in capsys.readouterr().out
    else:
        assert "no shared guest on vcan0" in status and "acldt vcan up" in status


# ---------------------------------------------------------------------------------------------
# User mistakes and missing pieces: clear errors, no traceback, no guest
# ---------------------------------------------------------------------------------------------


def test_missing_linux_uml_names_the_package(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("BUS_DEFS_VCAN", "uml")
    monkeypatch.setattr(uml.kernel, "find_binary", lambda: None)
    with pytest.raises(VcanError, match="user-mode-linux"):
        run_on_vcan(["true"])
    assert vcan_main(["status"]) == 1
    err = capsys.readouterr().err
    assert "apt-get install user-mode-linux" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("channel", ["", "bad name", "x" * 16, "a/b"])
def test_bad_channel_name_is_a_clear_error(channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(VcanError, match="invalid channel name"):
        run_on_vcan(["true"], channel=channel)
    assert vcan_main(["status", "--channel", channel]) == 2  # bad input
    assert "invalid channel name" in capsys.readouterr().err


@pytest.mark.parametrize("argv", ["echo hi", [], ["echo", 3]])
def test_command_must_be_a_list_of_strings(argv: object) -> None:
    with pytest.raises(VcanError, match="non-empty list of strings"):
        run_on_vcan(argv)  # type: ignore[arg-type]


def test_bad_arguments(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(VcanError, match="does not exist"):
        run_on_vcan(["true"], cwd=tmp_path / "missing")
    with pytest.raises(VcanError, match="positive"):
        run_on_vcan(["true"], timeout=0)
    monkeypatch.setenv("BUS_DEFS_VCAN", "sometimes")
    with pytest.raises(VcanError, match="auto, native or uml"):
        run_on_vcan(["true"])
    assert vcan_main(["frobnicate"]) == 2
    assert vcan_main(["shell", "-c", "true", "--", "true"]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_native_runner_reports_status_like_the_guest(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    env = dict(os.environ)
    assert vcan.run_native(["sh", "-c", "exit 3"], cwd=str(tmp_path), env=env, timeout=None) == 3
    assert vcan.run_native(["sh", "-c", "kill -9 $$"], cwd=str(tmp_path), env=env, timeout=None) == 128 + 9
    assert vcan.run_native(["no-such-command-xyz"], cwd=str(tmp_path), env=env, timeout=None) == 127
    start = time.monotonic()
    assert vcan.run_native(["sleep", "30"], cwd=str(tmp_path), env=env, timeout=0.5) == EXIT_TIMEOUT
    assert time.monotonic() - start < 5
    assert any("did not finish within 0.5 s" in r.getMessage() for r in caplog.records)


@pytest.mark.skipif(vcan.native_vcan_available(), reason="the host kernel has vcan here")
def test_ensure_vcan_explains_the_fallback_where_the_host_has_no_vcan() -> None:
    with pytest.raises(VcanError, match="acldt vcan shell"):
        vcan.ensure_vcan("vcan0")


def test_init_script_is_valid_shell_for_awkward_input(tmp_path: Path) -> None:
    kernel = uml.UmlKernel(
        binary=Path("/usr/bin/linux.uml"),
        version="6.1.176",
        module_dir=Path("/usr/lib/uml/modules/6.1.176"),
        modules=(("can", Path("/m/can.ko")), ("vcan", Path("/m/vcan.ko"))),
    )
    for interactive in (False, True):
        script = uml.init_script(
            kernel=kernel,
            channel="vcan0",
            argv=["a=b", "it's", "$(rm -rf /)", "\n"],
            cwd="/tmp/it's here",
            env={"X": "'; halt -f; '", "Y": "$(reboot)"},
            folder=tmp_path,
            interactive=interactive,
            stderr_line=1,
            term_size=os.terminal_size((80, 24)),
        )
        path = tmp_path / "init.sh"
        path.write_text(script)
        assert subprocess.run(["sh", "-n", str(path)], check=False, capture_output=True).returncode == 0
        assert "'$(rm -rf /)'" in script and "'X='\"'\"'; halt -f; '\"'\"''" in script


def test_the_observer_says_what_the_bus_carried_and_passes_the_status_on(tmp_path: Path) -> None:
    """VCAN-24: ``acldt vcan shell``'s observer runs the command, gives back its status (128+N after a
    signal, 127 not found) and then says what the interface carried meanwhile (here ``lo``, which every
    host has: the same statistics file as a vcan's); the guests raise the observers' default buffer."""
    from acldt_opt.bus_host import observe

    script = Path(observe.__file__)
    assert observe.tx_packets("lo") is not None and observe.tx_packets("no-such-link") is None

    def run(*command: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-I", str(script), "--channel", "lo", "--", *command],
                              capture_output=True, text=True, timeout=60, check=False)

    done = run("sh", "-c", "echo out; exit 3")
    assert (done.returncode, done.stdout) == (3, "out\n")
    assert re.fullmatch(r"acldt vcan shell: lo carried \d+ frames while the command ran \(the interface's "
                        r"tx_packets\); a capture of all of them has as many lines\n", done.stderr), done.stderr
    killed = run("sh", "-c", "kill -TERM $$")
    assert killed.returncode == 128 + signal.SIGTERM and "lo carried" in killed.stderr
    missing = run("no-such-command-xyz")
    assert missing.returncode == 127 and "no-such-command-xyz: command not found" in missing.stderr
    assert "not readable" in observe.carried_line("p", "vcan0", None, 5)
    script_text = uml.init_template()
    assert "@RCVBUF@ >/proc/sys/net/core/rmem_default" in script_text and observe.OBSERVER_RCVBUF == 32 << 20


def test_uml_package_data_ships_with_the_package() -> None:
    import tomllib

    root = Path(__file__).resolve().parent.parent
    data = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))
    declared = data["tool"]["setuptools"]["package-data"]["acldt_opt"]
    for name in ("bus_host/uml/shim.c", "bus_host/uml/init.sh"):
        assert name in declared, f"{name} must be package data of acldt_opt"
        assert (root / "acldt_opt" / name).is_file()
    assert "PTRACE_SETREGSET" in uml.shim_source()
    template = uml.init_template()
    assert template.startswith("#!/bin/sh") and "@LAUNCH@" in template
