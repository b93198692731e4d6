"""The shared guest (``acldt vcan up``): one bus that several commands share (docs/vcan.md, VCAN-12…22).

Tests marked ``vcan`` run real commands on a real bus. On a host kernel without CAN the module's
bench is one User-Mode Linux guest booted once (about 2 s) and stopped in the fixture's finalizer;
a few tests boot a second one (another channel, a replaced guest). Every bench of the test session
lives in the session's own folder (``BUS_DEFS_BENCH_DIR``, tests/conftest.py), never the user's.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import pty
import re
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import default_sigint
from uml_procs import live_guests, wait_until

from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.uml.shared_guest import STALE_S, SharedGuest, host_root
from acldt_opt.bus_host.vcan import EXIT_TIMEOUT, BusHost, NativeJob, VcanError, run_on_vcan
from acldt_opt.cli.vcan import vcan_main

ROOT = Path(__file__).resolve().parent.parent
BUS_AVAILABLE = vcan.native_vcan_available() or uml.uml_available()
NATIVE = vcan.native_vcan_available("vcan0")
needs_bus = pytest.mark.skipif(not BUS_AVAILABLE, reason="neither native vcan nor user-mode-linux here")
needs_uml = pytest.mark.skipif(NATIVE or not uml.uml_available(), reason="the persistent guest is UML's")
needs_can_utils = pytest.mark.skipif(not (shutil.which("candump") and shutil.which("cansend")),
                                     reason="can-utils not installed")


def _guests_under(root: Path) -> list[int]:
    """Live linux.uml processes whose uml_dir is under ``root`` (this session's benches)."""
    return live_guests(f"uml_dir={root}/".encode())


def _wait_until(predicate, seconds: float = 10.0) -> bool:
    return wait_until(predicate, seconds)


def _jobs(bench: BusHost) -> list[dict]:
    return bench.info().jobs


@pytest.fixture(scope="module")
def bench():
    """The module's shared guest on vcan0, stopped (no guest left) at the end — and tied to
    this process, so that even a killed test run leaves no guest."""
    if not BUS_AVAILABLE:
        pytest.skip("neither native vcan nor user-mode-linux here")
    b = BusHost("vcan0")
    info = b.up(persist=False)
    assert info.alive, info
    yield b
    if b.mode == "uml":
        assert b.down()
        assert _wait_until(lambda: not _guests_under(host_root()), 15), _guests_under(host_root())
        assert not (host_root() / "vcan0").exists()


# ---------------------------------------------------------------------------------------------
# Jobs on the bench
# ---------------------------------------------------------------------------------------------


@pytest.mark.vcan
@needs_bus
def test_run_on_vcan_attaches_and_gives_back_status_and_output_exactly(
    bench: BusHost, capfdbinary: pytest.CaptureFixture[bytes], caplog: pytest.LogCaptureFixture
) -> None:
    """VCAN-13: exit status, stdout (byte for byte) and stderr of a job come back; one INFO line."""
    caplog.set_level(logging.DEBUG, logger="acldt_opt.bus_host.vcan")
    code = ("import sys; sys.stdout.buffer.write(bytes(range(256)) * 2048); sys.stdout.flush();"
            "sys.stderr.write('to-stderr\\n'); sys.exit(7)")
    assert run_on_vcan([sys.executable, "-c", code], timeout=120) == 7
    out, err = capfdbinary.readouterr()
    assert out == bytes(range(256)) * 2048  # 512 KiB, nothing added, nothing lost
    assert err == b"to-stderr\n"
    records = [r for r in caplog.records if r.name == "acldt_opt.bus_host.vcan"]
    assert len(records) == 1, [r.getMessage() for r in records]
    if bench.mode == "uml":
        assert "attached to the shared guest on vcan0" in records[0].getMessage()
    assert run_on_vcan(["sh", "-c", "kill -9 $$"]) == 128 + 9
    assert run_on_vcan(["no-such-command-xyz"]) == 127
    assert b"no-such-command-xyz" in capfdbinary.readouterr().err


@pytest.mark.vcan
@needs_bus
def test_a_jobs_environment_and_working_folder_are_exactly_the_callers(bench: BusHost, tmp_path: Path) -> None:
    """VCAN-14: the job's environment is exactly the one given (plus the guest marker), names that
    are not shell identifiers included; it runs in the given folder."""
    folder = tmp_path / "a folder with 'quotes' and spaces"
    folder.mkdir()
    env = {"PATH": os.environ["PATH"], "VALUE": "a b 'c' \"d\" $HOME `x` \\ ;\nsecond line", "EMPTY": "",
           "BASH_FUNC_f%%": "() {  echo f\n}", "PYTHONPATH": os.environ.get("PYTHONPATH", "")}
    code = ("import os, sys; sys.stdout.buffer.write(os.getcwd().encode() + b'\\n' "
            "+ open('/proc/self/environ', 'rb').read())")
    with bench.submit([sys.executable, "-c", code], env=env, cwd=folder) as job:
        assert job.wait(timeout=120) == 0, job.stderr_path.read_text()
        where, _, environ = job.stdout_path.read_bytes().partition(b"\n")
    assert where.decode() == str(folder)
    got = dict(item.split("=", 1) for item in environ.decode().split("\0") if item)
    expected = dict(env, **({"BUS_DEFS_VCAN_GUEST": "vcan0"} if bench.mode == "uml" else {}))
    assert got == expected


@pytest.mark.vcan
@needs_bus
@needs_can_utils
def test_two_jobs_share_one_bus(bench: BusHost, tmp_path: Path) -> None:
    """VCAN-12: a capture in one job sees the frames another job sends (two terminals, one bus)."""
    sender = "i=0; while [ $i -lt 400 ]; do cansend vcan0 123#DEADBEEF; sleep 0.05; i=$((i+1)); done"
    with bench.submit(["candump", "-L", "-n", "3", "vcan0"], cwd=tmp_path) as dump:
        with bench.submit(["sh", "-c", sender], cwd=tmp_path) as send:
            assert dump.wait(timeout=60) == 0, dump.stderr_path.read_text()
            send.cancel(signal.SIGTERM)
            assert send.wait(timeout=10) == 128 + signal.SIGTERM
        lines = dump.stdout_path.read_text().splitlines()
    assert len(lines) == 3 and all(line.endswith("vcan0 123#DEADBEEF") for line in lines), lines


@pytest.mark.vcan
@needs_bus
def test_a_timeout_kills_the_job_on_the_bench(bench: BusHost, caplog: pytest.LogCaptureFixture) -> None:
    """VCAN-15: a job that outlives its timeout is killed; exit status 124; the bench goes on."""
    start = time.monotonic()
    assert run_on_vcan(["sleep", "60"], timeout=2) == EXIT_TIMEOUT
    assert time.monotonic() - start < 2 + 5
    assert any("did not finish within 2 s" in r.getMessage() for r in caplog.records)
    assert _wait_until(lambda: not _jobs(bench), 5), _jobs(bench)
    assert bench.alive()



def _client(*command: str, lease_s: float | None = None) -> subprocess.Popen:
    env = dict(os.environ)
    if lease_s is not None:
        env["BUS_DEFS_BENCH_LEASE_S"] = str(lease_s)
    proc = subprocess.Popen([sys.executable, "-m", "acldt_opt.cli", "vcan", "shell", "--attach", "--", *command],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=default_sigint)
    assert proc.stdout is not None
    assert proc.stdout.readline() == "started\n"
    return proc


@pytest.mark.vcan
@needs_uml
def test_a_killed_client_has_its_job_killed(bench: BusHost) -> None:
    """VCAN-16: SIGKILL of the client (no handler runs): its job dies once the lease expires."""
    proc = _client("sh", "-c", "echo started; exec sleep 120", lease_s=2)
    try:
        # the shell's command runs under its observer (acldt_opt/bus_host/observe.py): the command follows "--"
        assert _wait_until(lambda: [j["argv"][j["argv"].index("--") + 1] for j in _jobs(bench)] == ["sh"], 5), (
            _jobs(bench))
        proc.kill()
        proc.wait(timeout=10)
        killed_at = time.monotonic()
        assert _wait_until(lambda: not _jobs(bench), 2 + 1 + 6), _jobs(bench)
        assert time.monotonic() - killed_at < 2 + 1 + 6  # lease + hostfs's 1 s mtime + a loaded host
    finally:
        proc.kill()
        proc.communicate()
    assert bench.alive()


@pytest.mark.vcan
@needs_uml
def test_ctrl_c_and_sigterm_of_the_client_stop_its_job(bench: BusHost) -> None:
    """VCAN-16: Ctrl-C sends the job SIGINT (it may clean up: its last words are relayed); SIGTERM
    is passed on, then kills the client as usual."""
    trap = "trap 'echo got-INT; exit 9' INT; echo started; while :; do sleep 0.1; done"
    proc = _client("sh", "-c", trap)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)  # (over 20 s once in a clean CI run, the host's disk slow)
    assert proc.returncode == 130, err
    assert out == "got-INT\n"
    assert "Traceback" not in err
    assert _wait_until(lambda: not _jobs(bench), 5), _jobs(bench)

    proc = _client("sh", "-c", "echo started; exec sleep 120")
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGTERM
    assert _wait_until(lambda: not _jobs(bench), 5), _jobs(bench)


@pytest.mark.vcan
@needs_uml
def test_an_interactive_shell_attaches_through_a_terminal(bench: BusHost) -> None:
    """VCAN-17: `acldt vcan shell` at a terminal: a shell on the bench's bus with a terminal of the
    caller's size, ^C reaching it, its exit status coming back."""
    import fcntl
    import struct
    import termios

    pid, fd = pty.fork()
    if pid == 0:  # child: a session with the pty as its terminal
        os.environ["SHELL"] = "/bin/sh"
        os.execv(sys.executable, [sys.executable, "-m", "acldt_opt.cli", "vcan", "shell"])
    fcntl.ioctl(fd, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 100, 0, 0))
    output = b""

    def read_until(marker: bytes, seconds: float = 60) -> None:
        nonlocal output
        deadline = time.monotonic() + seconds
        while marker not in output and time.monotonic() < deadline:
            if select.select([fd], [], [], 0.1)[0]:
                try:
                    output += os.read(fd, 4096)
                except OSError:
                    return

    try:
        read_until(b"attached to the shared guest")
        deadline = time.monotonic() + 60  # the guest shell's prompt: our terminal is raw by then
        while not re.search(rb"[#$] $", output) and time.monotonic() < deadline:
            read_until(b"\xff", 0.1)
        # typed text comes back as echo: look for what only the commands print
        os.write(fd, b"echo $((6*7)); tty; stty size; test -e /sys/class/net/vcan0 && echo has-$((1+1))-vcan0\n")
        read_until(b"has-2-vcan0\r\n")
        os.write(fd, b"sleep 60\n")
        time.sleep(0.5)
        os.write(fd, b"\x03")  # ^C: the guest's terminal turns it into SIGINT for sleep
        os.write(fd, b"echo after-$((2+2)); exit 3\n")
        read_until(b"after-4\r\n", 30)
        read_until(b"\xff", 5)  # until the client exits (EIO)
        _, status = os.waitpid(pid, 0)
    finally:
        with contextlib.suppress(ChildProcessError, ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        os.close(fd)
    text = output.decode(errors="replace")
    assert os.waitstatus_to_exitcode(status) == 3, text
    assert "\r\n42\r\n" in text and "/dev/pts/" in text and "30 100" in text
    assert "^C" in text and "after-4" in text


# ---------------------------------------------------------------------------------------------
# Starting, stopping, replacing benches
# ---------------------------------------------------------------------------------------------


@pytest.mark.vcan
@needs_uml
def test_up_status_down_of_a_second_channel(bench: BusHost, capsys: pytest.CaptureFixture[str]) -> None:
    """VCAN-18, VCAN-19: `acldt vcan up/status/down` on vcan1 while vcan0's bench runs: a second
    guest, a bus of its own; status shows pid, uptime, heartbeat and jobs; down leaves nothing."""
    assert vcan_main(["up", "--channel", "vcan1"]) == 0
    try:
        up = capsys.readouterr().out
        assert re.search(r"shared guest on vcan1 is up: User-Mode Linux guest pid \d+ \(booted in [\d.]+ s\)", up)
        assert vcan_main(["up", "--channel", "vcan1"]) == 0
        assert "already up" in capsys.readouterr().out
        pid1, pid0 = BusHost("vcan1").info().pid, bench.info().pid
        assert pid1 and pid0 and pid1 != pid0 and len(_guests_under(host_root()) ) >= 2
        only_vcan1 = "test -e /sys/class/net/vcan1 && ! test -e /sys/class/net/vcan0 && echo started && sleep 30"
        client = subprocess.Popen([sys.executable, "-m", "acldt_opt.cli", "vcan", "shell", "--channel", "vcan1",
                                   "--attach", "-c", only_vcan1], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                  text=True)
        assert client.stdout is not None and client.stdout.readline() == "started\n"
        assert _wait_until(lambda: len(BusHost("vcan1").info().jobs) == 1, 5)
        assert vcan_main(["status", "--channel", "vcan1"]) == 0
        status = capsys.readouterr().out
        assert re.search(rf"shared guest on vcan1: up \(guest pid {pid1}, up [\d.]+ s, heartbeat [\d.]+ s ago, "
                         r"1 job\(s\) running\)", status), status
        assert "sleep 30" in status
    finally:
        assert vcan_main(["down", "--channel", "vcan1"]) == 0
    assert "shared guest on vcan1 stopped" in capsys.readouterr().out
    assert client.wait(timeout=10) == 128 + signal.SIGTERM  # its job was stopped with the bench
    assert client.stdout is not None and client.stdout.read() == ""
    assert not (host_root() / "vcan1").exists()
    assert _wait_until(lambda: pid1 not in _guests_under(host_root()), 10)
    assert vcan_main(["down", "--channel", "vcan1"]) == 0
    assert "no shared guest on vcan1; nothing to do" in capsys.readouterr().out
    assert bench.alive()


@pytest.mark.vcan
@needs_uml
def test_a_killed_guest_is_detected_and_a_fresh_one_started(bench: BusHost, caplog: pytest.LogCaptureFixture) -> None:
    """VCAN-20: the guest SIGKILLed (all its linux.uml processes): the bench is reported dead; the
    next bus command starts a fresh guest (a WARNING says so) and runs on it."""
    old = bench.info().pid
    assert old and old in _guests_under(host_root())
    os.killpg(old, signal.SIGKILL)
    assert _wait_until(lambda: bench.info().state == "dead", 10), bench.info()
    assert f"guest pid {old} is gone" in bench.info().reason
    caplog.set_level(logging.INFO, logger="acldt_opt.bus_host.vcan")
    assert run_on_vcan(["sh", "-c", "test -e /sys/class/net/vcan0"], timeout=180) == 0
    messages = [r.getMessage() for r in caplog.records if r.name == "acldt_opt.bus_host.vcan"]
    assert any(f"had stopped (guest pid {old} is gone); started a fresh one" in m for m in messages), messages
    new = bench.info()
    assert new.alive and new.pid != old
    assert old not in _guests_under(host_root())
    meta = json.loads((host_root() / "vcan0" / "bench.json").read_text())
    assert meta["persist"] is False  # the replacement of a bench tied to this process is tied too


@pytest.mark.vcan
@needs_uml
def test_a_bench_tied_to_its_process_goes_with_it(tmp_path: Path) -> None:
    """VCAN-21: BusHost.up(persist=False): SIGKILL of the process that started it stops the guest and
    removes its state (so tests and optimisers leave no guest behind)."""
    code = ("from acldt_opt.bus_host.vcan import BusHost; import time; info = BusHost('vcan2').up(persist=False); "
            "print(info.pid, flush=True); time.sleep(120)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        pid = int(proc.stdout.readline())
        assert pid in _guests_under(host_root())
        proc.kill()
        proc.wait(timeout=10)
    finally:
        proc.kill()
    assert _wait_until(lambda: pid not in _guests_under(host_root()), 15)
    assert _wait_until(lambda: not (host_root() / "vcan2").exists(), 15)


def _acldt_proc(*args: str, **kw) -> subprocess.Popen:
    """``acldt ARGS`` in a second terminal (a process of its own, output in pipes)."""
    return subprocess.Popen([sys.executable, "-m", "acldt_opt.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint, **kw)


@pytest.mark.vcan
@needs_bus
@needs_can_utils
@pytest.mark.slow  # ~1 min in the guest
def test_observers_in_other_terminals_get_every_frame_of_a_run_and_say_so(bench: BusHost, tmp_path: Path) -> None:
    """VCAN-12, VCAN-24: with the shared guest up, a plain `candump -L vcan0` typed in `acldt vcan shell`
    (no -r: the guest's default receive buffer), `acldt record` and the candump of `acldt sil --candump`
    each get every frame of a lockstep run (500 of 500 of every 10 ms frame), and each says so."""
    from acldt_opt.bench.launcher import settle_capture
    from bus_defs import dbc

    plain = tmp_path / "plain.log"
    shell = _acldt_proc("vcan", "shell", "--attach", "--", "sh", "-c", f"echo started; exec candump -L vcan0 > {plain}")
    record = None
    try:
        assert shell.stdout is not None and shell.stdout.readline() == "started\n"
        record = _acldt_proc("record", "--rrd", str(tmp_path / "run.rrd"), "--until-result", "--timeout", "600")
        assert record.stderr is not None
        while "acldt record: recording" not in (line := record.stderr.readline()):
            assert line, "acldt record ended before recording"
        time.sleep(1.0)  # both observers hold their sockets
        sil = subprocess.run([sys.executable, "-m", "acldt_opt.cli", "sil", "--case", "1", "--point", "final",
                              "--no-compare", "--candump", str(tmp_path / "sil.log")],
                             capture_output=True, text=True, timeout=600, check=False)
        assert sil.returncode == 0, sil.stderr
        _, record_err = record.communicate(timeout=120)
        assert record.returncode == 0, record_err
        settle_capture(plain, quiet_s=1.0, timeout=60)  # the plain candump catches up (Ctrl-C drops its queue)
        shell.send_signal(signal.SIGINT)
        _, shell_err = shell.communicate(timeout=60)
    finally:
        for proc in (shell, record):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.communicate()
    lines = [line for line in plain.read_text().splitlines() if "#" in line]
    counts: dict[str, int] = {}
    for line in lines:
        name = dbc.frame_name(int(line.split()[2].split("#")[0], 16))
        counts[name] = counts.get(name, 0) + 1
    cyclic = [n for n in dbc.frame_names() if dbc.cycle_time(n) == 0.010 and n != "FSW_TLM_MEAS"]
    assert {n: counts.get(n, 0) for n in cyclic} == dict.fromkeys(cyclic, 500), "the plain candump lost frames"
    # ... and each observer says so: the shell what the bus carried (all of it in the capture),
    carried = re.search(r"vcan0 carried (\d+) frames while the command ran", shell_err)
    assert carried and int(carried[1]) == len(lines), shell_err
    # the recorder what it saw against the bus's count and the run's cycles,
    said = re.search(r"saw (\d+) of the (\d+) frames vcan0 carried while recording .*: none lost; "
                     r"every 10 ms frame 500 of 500 \(22 frames\)", record_err)
    assert said and int(said[1]) >= int(said[2]) > 500 * 22, record_err
    # the bench what it sent, and what its own candump holds against it
    assert "bus: the bench sent each of its 22 10 ms frames 500 times (once a cycle); vcan0 carried" in sil.stdout
    assert re.search(r"candump \S+: \d+ frames; every 10 ms frame 500 of 500 \(22 frames\)", sil.stdout), sil.stdout


# ---------------------------------------------------------------------------------------------
# Without a guest: judging a bench's state, errors, the native job
# ---------------------------------------------------------------------------------------------


def _fake_bench(root: Path, channel: str, **meta: object) -> SharedGuest:
    folder = root / channel
    (folder / "jobs").mkdir(parents=True)
    (folder / "bench.json").write_text(json.dumps({"channel": channel, "umid": "fake-umid", **meta}))
    return SharedGuest(channel, root=root)


def test_a_bench_is_judged_by_its_guest_and_its_heartbeat(tmp_path: Path) -> None:
    """VCAN-20: dead when the guest pid is gone (or is some other program), hung when the heartbeat
    is stale, booting while its starter still runs, incompatible with another job protocol."""
    now = time.time()
    gone = subprocess.Popen(["true"])
    gone.wait()
    assert _fake_bench(tmp_path, "a", pid=gone.pid, started=now).info().state == "dead"
    assert _fake_bench(tmp_path, "b", pid=os.getpid(), started=now).info().state == "dead"  # not a guest
    booting = _fake_bench(tmp_path, "c", pid=None, started=now, started_by=os.getpid())
    assert booting.info().state == "booting"
    interrupted = _fake_bench(tmp_path, "d", pid=None, started=now, started_by=gone.pid)
    assert interrupted.info().state == "dead" and "interrupted" in interrupted.info().reason
    fake_guest = subprocess.Popen(["sh", "-c", "sleep 60", "umid=fake-umid"])
    try:
        b = _fake_bench(tmp_path, "e", pid=fake_guest.pid, started=now - 1000)
        beat = tmp_path / "e" / "heartbeat"
        beat.write_text(json.dumps({"protocol": 1, "jobs": []}))
        assert b.info().state == "up" and b.alive()
        os.utime(beat, (now - STALE_S - 2, now - STALE_S - 2))
        assert b.info().state == "hung" and "heartbeat" in b.info().reason
        beat.write_text(json.dumps({"protocol": 99, "jobs": []}))
        assert b.info().state == "incompatible"
        with pytest.raises(VcanError, match="job protocol 99"):
            b.ensure()
    finally:
        fake_guest.kill()
        fake_guest.wait()
    assert SharedGuest("f", root=tmp_path).info().state == "absent"


def test_a_booting_bench_without_heartbeat_for_too_long_is_hung(tmp_path: Path) -> None:
    fake_guest = subprocess.Popen(["sh", "-c", "sleep 60", "umid=fake-umid"])
    try:
        b = _fake_bench(tmp_path, "a", pid=fake_guest.pid, started=time.time())
        assert b.info().state == "booting"
        b = _fake_bench(tmp_path, "b", pid=fake_guest.pid, started=time.time() - 1000)
        assert b.info().state == "hung" and "no heartbeat" in b.info().reason
    finally:
        fake_guest.kill()
        fake_guest.wait()


def test_bench_errors_are_clear(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                tmp_path: Path) -> None:
    """VCAN-22: no bench → an error saying what to run (exit 1); bad input → exit 2."""
    monkeypatch.setenv("BUS_DEFS_BENCH_DIR", str(tmp_path))
    if not NATIVE and uml.uml_available():
        assert vcan_main(["shell", "--attach", "--channel", "vcan7", "--", "true"]) == 1
        assert "no shared guest on vcan7: run `acldt vcan up --channel vcan7`" in capsys.readouterr().err
        with pytest.raises(VcanError, match="no shared guest on vcan7: run `acldt vcan up"):
            SharedGuest("vcan7").submit(["true"], env={}, cwd="/")
    assert vcan_main(["up", "--channel", "bad name"]) == 2
    assert vcan_main(["shell", "--timeout", "0", "--", "true"]) == 2
    assert vcan_main(["shell", "-c", "true", "--", "true"]) == 2
    err = capsys.readouterr().err
    assert "invalid channel name" in err and "--timeout must be a positive" in err and "Traceback" not in err
    with pytest.raises(VcanError, match="non-empty list of strings"):
        BusHost("vcan7").submit("echo hi")  # type: ignore[arg-type]


def test_the_bench_folder_follows_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """VCAN-22: $BUS_DEFS_BENCH_DIR, else $ACLDT_STATE_DIR/bench, else the checkout's .acldt/bench, else
    (an installed package) $XDG_STATE_HOME/acldt/bench, else ~/.local/state/acldt/bench."""
    from bus_defs import state

    monkeypatch.setenv("BUS_DEFS_BENCH_DIR", str(tmp_path / "here"))
    assert host_root() == tmp_path / "here"
    assert SharedGuest("vcan3").folder == tmp_path / "here" / "vcan3"
    monkeypatch.delenv("BUS_DEFS_BENCH_DIR")
    monkeypatch.setenv("ACLDT_STATE_DIR", str(tmp_path / "all"))
    assert host_root() == tmp_path / "all" / "bench"
    monkeypatch.delenv("ACLDT_STATE_DIR", raising=False)
    assert host_root() == ROOT / ".acldt" / "bench"  # this checkout's own
    monkeypatch.setattr(state, "checkout_root", lambda: None)  # as an installed package
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    assert host_root() == tmp_path / "state" / "acldt" / "bench"
    monkeypatch.delenv("XDG_STATE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert host_root() == tmp_path / "home" / ".local" / "state" / "acldt" / "bench"


def test_a_native_job_reports_like_a_guest_job(tmp_path: Path) -> None:
    """The native bench's jobs (host processes) have the same interface and statuses."""
    env = dict(os.environ)
    with NativeJob(["sh", "-c", "echo out; echo err >&2; exit 4"], env=env, cwd=str(tmp_path)) as job:
        assert job.wait(timeout=30) == 4
        assert job.stdout_path.read_text() == "out\n" and job.stderr_path.read_text() == "err\n"
    assert not job.stdout_path.exists()  # close() deleted the output
    with NativeJob(["no-such-command-xyz"], env=env, cwd=str(tmp_path)) as job:
        assert job.wait() == 127
    with NativeJob(["sleep", "30"], env=env, cwd=str(tmp_path)) as job:
        assert job.wait(timeout=0.2) is None
        job.cancel(signal.SIGTERM)
        assert job.wait(timeout=10) == 128 + signal.SIGTERM
    read, write = os.pipe()
    with NativeJob(["sh", "-c", "echo streamed; exit 5"], env=env, cwd=str(tmp_path)) as job:
        assert job.stream(write, None) == 5
    os.close(write)
    assert os.read(read, 100) == b"streamed\n"
    os.close(read)
    # what has been relayed is given back to the disk (a capture can run for hours)
    with open(os.devnull, "wb") as null, NativeJob(["head", "-c", "9000000", "/dev/zero"], env=env,
                                                    cwd=str(tmp_path)) as job:
        assert job.stream(null.fileno(), None) == 0
        st = job.stdout_path.stat()
        assert st.st_size == 9000000 and st.st_blocks * 512 <= (4 << 20) + (64 << 10)
