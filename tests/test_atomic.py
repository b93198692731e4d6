"""bus_defs.atomic.write_atomic: the one temp-file-then-rename helper (issue 22)."""

from __future__ import annotations

import ast
import os
import stat
import sys
from pathlib import Path

import pytest

from bus_defs import mailbox as atomic  # the implementation (bus_defs.atomic re-exports it)
from bus_defs.atomic import write_atomic

ROOT = Path(__file__).resolve().parent.parent


def test_it_writes_bytes_and_text_and_replaces_the_old_content(tmp_path: Path) -> None:
    target = tmp_path / "f.json"
    write_atomic(target, b"\x00\x01")
    assert target.read_bytes() == b"\x00\x01"
    write_atomic(target, "α=1")
    assert target.read_text(encoding="utf-8") == "α=1"
    write_atomic(target, "x", durable=False)
    assert target.read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]  # no temporary file left


def test_a_crash_between_write_and_replace_leaves_the_old_file_intact(tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "counters.json"
    target.write_text('{"freshness": 7}')

    def crash(src, dst):
        assert Path(src).read_bytes() == b'{"freshness": 8}'  # the new content was written whole ...
        raise OSError("power lost")  # ... and the rename never happened

    monkeypatch.setattr(atomic.os, "replace", crash)
    with pytest.raises(OSError, match="power lost"):
        write_atomic(target, '{"freshness": 8}')
    assert target.read_text() == '{"freshness": 7}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["counters.json"]


def test_a_failed_write_leaves_no_file_where_there_was_none(tmp_path: Path, monkeypatch) -> None:
    def crash(fd):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "fsync", crash)
    with pytest.raises(OSError, match="disk full"):
        write_atomic(tmp_path / "new.json", "{}")
    assert list(tmp_path.iterdir()) == []


def test_durable_writes_sync_the_file_and_its_folder(tmp_path: Path, monkeypatch) -> None:
    synced: list[int] = []
    real = os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    write_atomic(tmp_path / "a", "1")
    assert len(synced) == 2  # the file before the rename, the folder after it
    synced.clear()
    write_atomic(tmp_path / "b", "1", durable=False)
    assert synced == []


def test_the_mode_is_the_umask_s_unless_given(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        write_atomic(tmp_path / "a", "1")
        write_atomic(tmp_path / "b", "1", mode=0o600)
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "b").stat().st_mode) == 0o600


def test_os_replace_is_written_out_only_in_the_file_transport() -> None:
    """One atomic write: every other module calls write_atomic, the guest's agent too (it loads bus_defs/mailbox.py)."""
    allowed = {ROOT / "bus_defs" / "mailbox.py"}
    users = sorted(str(p.relative_to(ROOT)) for pkg in ("bus_defs", "plant_sim", "flight_sw", "acldt_opt")
                   for p in (ROOT / pkg).rglob("*.py") if "os.replace(" in p.read_text(encoding="utf-8")
                   and p not in allowed)
    assert users == []


def test_the_guest_agent_imports_only_the_standard_library() -> None:
    tree = ast.parse((ROOT / "acldt_opt" / "bus_host" / "uml" / "agent.py").read_text(encoding="utf-8"))
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert names - {"__future__"} <= set(sys.stdlib_module_names)


def test_the_nodes_counters_are_one_store(tmp_path: Path) -> None:
    """The plant's LastFreshness and the flight software's CounterFile are bus_defs.freshness.CounterStore:
    the same file format, the same refusal of a damaged or out-of-range file (each with its own error)."""
    from bus_defs import secoc
    from bus_defs.freshness import CounterStore
    from flight_sw.errors import ParamError
    from flight_sw.freshness import CounterFile, SecurityCounters

    plant, fsw = secoc.LastFreshness(tmp_path / "plant.json"), CounterFile(tmp_path / "fsw.json")
    assert isinstance(plant.store, CounterStore) and isinstance(fsw._store, CounterStore)
    assert plant.accept(5)
    fsw.store(SecurityCounters(freshness=9, version=2))
    assert CounterStore(tmp_path / "plant.json", {"freshness": 2**32 - 1}).load() == {"freshness": 5}
    assert CounterStore(tmp_path / "fsw.json", {"freshness": 2**32 - 1, "version": 0xFFFF}).load() \
        == {"freshness": 9, "version": 2}
    (tmp_path / "plant.json").write_text('{"freshness": 4294967296}')
    with pytest.raises(secoc.BenchKeyError, match="out of range"):
        secoc.LastFreshness(tmp_path / "plant.json")
    (tmp_path / "fsw.json").write_text('{"freshness": 1, "version": -1}')
    with pytest.raises(ParamError, match="out of range"):
        CounterFile(tmp_path / "fsw.json").load()
    assert CounterStore(None, {"freshness": 1}).load() == {"freshness": 0}
