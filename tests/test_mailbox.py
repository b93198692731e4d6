"""bus_defs.mailbox: the one file transport of the guest's job protocol and the bench worker (issue 22, BUSEV-12)."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bus_defs import atomic, mailbox
from bus_defs.mailbox import Flag, Heartbeat, HeartbeatWatcher, post_json, read_json, read_text, wait_json

ROOT = Path(__file__).resolve().parent.parent
AGENT = ROOT / "acldt_opt" / "bus_host" / "uml" / "agent.py"


def test_a_message_is_posted_whole_and_read_back(tmp_path: Path) -> None:
    post_json(tmp_path / "req-000001.json", {"seq": 1, "table": {"K": float.hex(0.5)}})
    assert read_json(tmp_path / "req-000001.json") == {"seq": 1, "table": {"K": "0x1.0000000000000p-1"}}
    post_json(tmp_path / "status.json", {"beat": 3}, durable=False)
    assert json.loads((tmp_path / "status.json").read_text()) == {"beat": 3}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["req-000001.json", "status.json"]
    assert atomic.write_atomic is mailbox.write_atomic  # one implementation


def test_an_absent_or_half_written_file_reads_as_nothing_yet(tmp_path: Path) -> None:
    assert read_json(tmp_path / "rep-000001.json") is None
    assert read_text(tmp_path / "rep-000001.json") is None
    (tmp_path / "rep-000001.json").write_text('{"seq": 1, "ok": tr')  # a writer that bypassed the transport
    assert read_json(tmp_path / "rep-000001.json") is None
    (tmp_path / "rep-000001.json").write_bytes(b'{"reason": "\xce')  # cut inside a UTF-8 character
    assert read_json(tmp_path / "rep-000001.json") is None


def test_a_crash_between_write_and_replace_leaves_the_old_message(tmp_path: Path, monkeypatch) -> None:
    post_json(tmp_path / "status.json", {"beat": 1})

    def crash(src, dst):
        raise OSError("power lost")

    monkeypatch.setattr(mailbox.os, "replace", crash)
    with pytest.raises(OSError, match="power lost"):
        post_json(tmp_path / "status.json", {"beat": 2})
    assert read_json(tmp_path / "status.json") == {"beat": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["status.json"]  # no temporary file left


def test_wait_json_returns_the_message_or_none_at_the_deadline_or_when_told_to_stop(tmp_path: Path) -> None:
    target = tmp_path / "req-000001.json"
    t0 = time.monotonic()
    assert wait_json(target, 0.1, poll_s=0.01) is None
    assert 0.1 <= time.monotonic() - t0 < 1.0
    threading.Timer(0.05, post_json, (target, {"seq": 1})).start()
    assert wait_json(target, 5.0, poll_s=0.01) == {"seq": 1}
    stop = Flag(tmp_path / "stop")
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert wait_json(tmp_path / "req-000002.json", None, poll_s=0.01, until=stop.is_set) is None
    assert time.monotonic() - t0 < 1.0


def test_the_heartbeat_counts_its_beats_and_keeps_its_fields(tmp_path: Path) -> None:
    hb = Heartbeat(tmp_path / "status.json", {"state": "starting", "runs": 0})
    hb.beat()
    assert read_json(hb.path) == {"beat": 1, "state": "starting", "runs": 0}
    hb.beat(state="ready", runs=hb.fields["runs"] + 1)
    assert read_json(hb.path) == {"beat": 2, "state": "ready", "runs": 1}
    plain = Heartbeat(tmp_path / "heartbeat", {"time": 0.0, "jobs": []}, counter=None)  # the agent's
    plain.beat(time=5.0)
    assert read_json(plain.path) == {"time": 5.0, "jobs": []}


def test_the_watcher_sees_a_stopped_writer_within_its_timeout(tmp_path: Path) -> None:
    hb = Heartbeat(tmp_path / "status.json", {"state": "ready"})
    hb.beat()
    hb.start(0.02)
    watch = HeartbeatWatcher(0.3, lambda: (read_json(hb.path) or {}).get("beat", -1), initial=-1)
    t_end = time.monotonic() + 0.8
    while time.monotonic() < t_end:  # a live writer: never stale, although it runs for longer than the timeout
        assert not watch.stale()
        time.sleep(0.02)
    hb.stop()
    stopped = time.monotonic()
    while not watch.stale():
        assert time.monotonic() - stopped < 0.3 + 0.5, "the stopped writer was not noticed"
        time.sleep(0.01)
    assert time.monotonic() - stopped >= 0.3 - 0.05  # not before the timeout (one beat may still land)


def test_the_watcher_judges_by_change_not_by_the_writer_s_clock() -> None:
    watch = HeartbeatWatcher(0.05, initial=None)
    assert not watch.stale(1_000_000.0)  # a first value is a change, whatever its size
    time.sleep(0.1)
    assert watch.stale(1_000_000.0)
    assert not watch.stale(3.0)  # a smaller value is a change too (a clock behind, a restarted counter)
    assert watch.stale(3.0, timeout=-1.0)  # the timeout may be given per look
    watch.restart(initial=3.0)
    assert not watch.stale(3.0)


def test_the_flag_file(tmp_path: Path) -> None:
    cancel = Flag(tmp_path / "cancel")
    assert not cancel.is_set() and cancel.read() is None
    cancel.set("15\n")
    assert cancel.is_set() and cancel.read() == "15\n"
    Flag(tmp_path / "stop").set()
    assert (tmp_path / "stop").read_text() == ""
    cancel.clear()
    cancel.clear()  # clearing twice is no error
    assert not cancel.is_set()


def test_the_transport_imports_only_the_standard_library() -> None:
    """The guest's agent loads bus_defs/mailbox.py by path under ``python -I``: no project import there."""
    for path in (ROOT / "bus_defs" / "mailbox.py", AGENT):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert not any(isinstance(n, ast.ImportFrom) and n.level for n in ast.walk(tree)), path
        assert names - {"__future__"} <= set(sys.stdlib_module_names), path


def test_the_agent_loads_the_transport_by_path_under_python_isolated(tmp_path: Path) -> None:
    """As the guest's init runs it: ``python -I agent.py`` from another folder, a bare environment."""
    probe = (f"import runpy, sys; g = runpy.run_path({str(AGENT)!r}, run_name='probe'); "
             "m = g['mailbox']; assert 'bus_defs' not in sys.modules and 'acldt_opt' not in sys.modules; "
             "print(m.__file__); m.post_json(sys.argv[1], {'ok': True}); print(m.read_json(sys.argv[1]))")
    out = subprocess.run([sys.executable, "-I", "-c", probe, str(tmp_path / "m.json")], cwd=tmp_path,
                         env={"PATH": os.environ.get("PATH", "")}, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [str(ROOT / "bus_defs" / "mailbox.py"), "{'ok': True}"]
    usage = subprocess.run([sys.executable, "-I", str(AGENT)], cwd=tmp_path, env={"PATH": os.environ.get("PATH", "")},
                           capture_output=True, text=True, timeout=60)
    assert usage.returncode == 2 and "usage: agent.py STATE CHANNEL" in usage.stderr  # it loaded and ran


def test_the_transport_file_ships_with_the_package() -> None:
    """``bus_defs`` is a package (``bus_defs*`` in pyproject's find): mailbox.py is installed beside acldt_opt,
    where the agent looks for it."""
    from acldt_opt.bus_host.uml import agent

    assert agent.MAILBOX_PATH == ROOT / "bus_defs" / "mailbox.py" and agent.MAILBOX_PATH.is_file()
    assert '"bus_defs*"' in (ROOT / "pyproject.toml").read_text()
