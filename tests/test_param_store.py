"""The flight software's parameter store without any bus: staging, every ACK reason, commits.

Requirements: docs/fsw_process.md (FSWP-5, FSWP-6).
"""

from __future__ import annotations

import numpy as np
import pytest

from bus_defs.dbc import param_table_crc
from bus_defs.freshness import FRESHNESS_WINDOW
from flight_sw import law
from flight_sw.errors import ParamError
from flight_sw.freshness import CounterFile, SecurityCounters
from flight_sw.param_store import REASONS, ParamStore
from flight_sw.params import PARAMS, default_table
from flight_sw.upload import BENCH_KEY, commit_mac

T = 0.01


def _f32(v: float) -> float:
    return float(np.float32(v))


VALUES = [_f32(getattr(default_table(), p.name)) for p in PARAMS]
CRC = param_table_crc(VALUES)


KEY = bytes(range(32))  # a test's own key (not the public one)


def _store(counters: CounterFile | None = None) -> ParamStore:
    return ParamStore(KEY, lambda t: law.design(t, T), counters)


def _stage(store: ParamStore, txn: int, values=VALUES, skip: int | None = None) -> None:
    for i, v in enumerate(values):
        if i != skip:
            assert store.set(txn, i, v, in_standby=True) == "OK"


def _commit(store: ParamStore, count: int = len(PARAMS), *, values=VALUES, in_standby: bool = True,
            mac: int | None = None, freshness: int | None = None, version: int | None = None,
            rollback: bool = False, key: bytes = KEY):
    """A commit as the tuner makes it (next freshness, next version, MAC over ``values``)."""
    freshness = store.freshness + 1 if freshness is None else freshness
    version = store.version + 1 if version is None else version
    if mac is None:
        mac = commit_mac(key, freshness=freshness, version=version, count=count, rollback=rollback,
                         values=values[:count])
    return store.commit(count, freshness=freshness, version=version, rollback=rollback, mac=mac,
                        in_standby=in_standby)


def _snapshot(store: ParamStore) -> tuple:
    return store.active, store.active_crc, store.active_txn, store.coeffs, store.version


def test_a_complete_authenticated_commit_becomes_active() -> None:
    store = _store()
    assert store.active is None and store.coeffs is None
    _stage(store, 3)
    res = _commit(store)
    assert (res.reason, res.txn, res.crc) == ("OK", 3, CRC)
    assert store.active_crc == CRC and store.active_txn == 3 and store.coeffs is not None
    assert store.active.k_f == VALUES[0]
    assert (store.freshness, store.version) == (1, 1)


@pytest.mark.parametrize("index,value,reason", [
    (0, 1e6, "OUT_OF_RANGE"),
    (0, -1.0, "OUT_OF_RANGE"),
    (13, 2.0, "OUT_OF_RANGE"),  # the filter order is 1 or 4
    (0, float("nan"), "NOT_FINITE"),
    (4, float("inf"), "NOT_FINITE"),
    (4, float("-inf"), "NOT_FINITE"),
    (len(PARAMS), 1.0, "BAD_INDEX"),
    (255, 1.0, "BAD_INDEX"),
], ids=["too-big", "negative-gain", "filter-order", "nan", "inf", "-inf", "first-bad-index", "index-255"])
def test_bad_values_are_refused_with_their_reason_and_unstaged(index: int, value: float, reason: str) -> None:
    store = _store()
    if index < len(PARAMS):
        assert store.set(1, index, VALUES[index], in_standby=True) == "OK"
    assert store.set(1, index, value, in_standby=True) == reason
    assert index not in store.staged


def test_set_and_commit_outside_standby_are_refused_and_change_nothing() -> None:
    store = _store()
    _stage(store, 1)
    assert _commit(store).reason == "OK"
    before, staged = _snapshot(store), dict(store.staged)
    assert store.set(2, 0, 2.0, in_standby=False) == "NOT_IN_STANDBY"
    assert store.staged == staged and store.staged_txn == 1  # not even a new transaction
    res = _commit(store, in_standby=False)
    assert res.reason == "NOT_IN_STANDBY" and res.crc == CRC
    assert _snapshot(store) == before and store.freshness == 1


def test_every_commit_refusal_leaves_the_active_table_alone() -> None:
    store = _store()
    _stage(store, 1)
    assert _commit(store).reason == "OK"
    before = _snapshot(store)
    other = list(VALUES)
    other[0] = _f32(2.5)
    other_crc = param_table_crc(other)
    _stage(store, 2, other, skip=len(PARAMS) - 1)
    res = _commit(store, values=other)
    assert (res.reason, res.crc) == ("INCOMPLETE_TABLE", 0)
    assert store.set(2, len(PARAMS) - 1, other[-1], in_standby=True) == "OK"
    assert _commit(store, len(PARAMS) - 1, values=other).reason == "INCOMPLETE_TABLE"
    assert _commit(store, values=VALUES).reason == "NOT_AUTHENTICATED"  # MAC of another table
    assert _commit(store, values=other, mac=0).reason == "NOT_AUTHENTICATED"
    assert _commit(store, values=other, key=BENCH_KEY).reason == "NOT_AUTHENTICATED"  # the public key
    assert _commit(store, values=other, freshness=1).reason == "STALE_FRESHNESS"
    assert _commit(store, values=other, version=1).reason == "ROLLBACK"
    assert _snapshot(store) == before
    res = _commit(store, values=other)
    assert (res.reason, res.crc) == ("OK", other_crc)  # the answer carries the staged CRC
    assert store.active_crc == other_crc and store.active_txn == 2


def test_commit_checks_in_order_standby_completeness_mac_freshness_rollback() -> None:
    store = _store()
    store.counters = SecurityCounters(5, 5)
    _stage(store, 1, skip=0)
    assert _commit(store, mac=0, freshness=1, version=1, in_standby=False).reason == "NOT_IN_STANDBY"
    assert _commit(store, mac=0, freshness=1, version=1).reason == "INCOMPLETE_TABLE"
    store.set(1, 0, VALUES[0], in_standby=True)
    assert _commit(store, mac=0, freshness=1, version=1).reason == "NOT_AUTHENTICATED"
    assert _commit(store, freshness=5, version=1).reason == "STALE_FRESHNESS"
    assert _commit(store, freshness=6, version=5).reason == "ROLLBACK"
    assert _commit(store, freshness=7, version=6).reason == "OK"


def test_a_new_transaction_restarts_the_staged_table() -> None:
    store = _store()
    _stage(store, 1)
    assert store.set(2, 0, VALUES[0], in_standby=True) == "OK"
    assert store.staged == {0: VALUES[0]} and store.staged_txn == 2
    assert _commit(store).reason == "INCOMPLETE_TABLE"
    assert store.active is None


def test_a_commit_with_nothing_staged_is_incomplete() -> None:
    res = _commit(_store(), 0)
    assert (res.reason, res.txn, res.crc) == ("INCOMPLETE_TABLE", 0, 0)


def test_a_table_the_design_refuses_is_out_of_range() -> None:
    def refuse(_table):
        raise ValueError("unstable filter")

    store = ParamStore(KEY, refuse)
    _stage(store, 1)
    assert _commit(store).reason == "OUT_OF_RANGE"
    assert store.active is None and store.active_crc == 0
    assert store.freshness == 1  # authentic and fresh: the freshness value is used up


# ------------------------------------------------------------------ attacks (docs/security.md)


def _table_b() -> list[float]:
    b = list(VALUES)
    b[0] = _f32(2.5)
    return b


def test_a_replayed_old_commit_never_makes_its_table_active_again(tmp_path) -> None:
    """SEC-1: upload A, upload B; A's recorded commit replayed verbatim: refused, B stays; also after
    257 more transactions, after RESET (the store is untouched by it) and after a restart."""
    path = tmp_path / "counters.json"
    store = _store(CounterFile(path))
    _stage(store, 1)
    fa, va = store.freshness + 1, store.version + 1
    mac_a = commit_mac(KEY, freshness=fa, version=va, count=len(PARAMS), rollback=False, values=VALUES)
    assert _commit(store, mac=mac_a, freshness=fa, version=va).reason == "OK"
    _stage(store, 2, _table_b())
    assert _commit(store, values=_table_b()).reason == "OK"
    b_crc = store.active_crc

    def replay_a(s: ParamStore, txn: int) -> str:
        _stage(s, txn)  # the recorded PARAM_SETs of A (their txn is whatever the attacker sends)
        return s.commit(len(PARAMS), freshness=fa, version=va, rollback=False, mac=mac_a, in_standby=True).reason

    assert replay_a(store, 1) == "STALE_FRESHNESS" and store.active_crc == b_crc
    for txn in range(3, 3 + 257):  # 257 more transactions: the freshness value does not wrap
        _stage(store, txn % 256, _table_b())
        assert _commit(store, values=_table_b()).reason == "OK"
    assert replay_a(store, 1) == "STALE_FRESHNESS"
    restarted = _store(CounterFile(path))  # a new process on the same counter file
    assert (restarted.freshness, restarted.version) == (store.freshness, store.version) == (259, 259)
    assert replay_a(restarted, 1) == "STALE_FRESHNESS" and restarted.active is None


def test_a_forged_table_signed_with_the_public_key_is_not_authenticated() -> None:
    """SEC-2: k_f = 9.9, kfb = 0 signed with the published default key: refused."""
    forged = list(VALUES)
    forged[0], forged[5] = _f32(9.9), 0.0
    store = _store()
    _stage(store, 7, forged)
    assert _commit(store, values=forged, key=BENCH_KEY).reason == "NOT_AUTHENTICATED"
    assert store.active is None and store.freshness == 0


def test_the_mac_covers_every_value_the_version_the_freshness_and_the_rollback_flag() -> None:
    base = dict(freshness=10, version=3, count=len(PARAMS), rollback=False, values=VALUES)
    mac = commit_mac(KEY, **base)
    assert mac.bit_length() <= 64 and mac != commit_mac(BENCH_KEY, **base)
    changed = [dict(base, freshness=11), dict(base, version=4), dict(base, rollback=True),
               dict(base, count=len(PARAMS) - 1, values=VALUES[:-1])]
    for i in range(len(VALUES)):
        v = list(VALUES)
        v[i] = float(np.nextafter(np.float32(v[i]), np.float32(np.inf)))
        changed.append(dict(base, values=v))
    assert all(commit_mac(KEY, **c) != mac for c in changed)


def test_a_rollback_needs_the_authenticated_override_flag() -> None:
    store = _store()
    _stage(store, 1)
    assert _commit(store, version=10).reason == "OK"
    assert _commit(store, version=9).reason == "ROLLBACK" and store.version == 10
    assert _commit(store, version=10).reason == "ROLLBACK"
    # the flag is inside the MAC: setting it on a commit signed without it does not authenticate
    f = store.freshness + 1
    mac = commit_mac(KEY, freshness=f, version=9, count=len(PARAMS), rollback=False, values=VALUES)
    assert store.commit(len(PARAMS), freshness=f, version=9, rollback=True, mac=mac, in_standby=True).reason \
        == "NOT_AUTHENTICATED"
    assert _commit(store, version=9, rollback=True).reason == "OK" and store.version == 9


def test_the_counters_are_on_disk_before_the_answer_and_a_damaged_file_stops_the_start(tmp_path) -> None:
    path = tmp_path / "sub" / "counters.json"
    store = _store(CounterFile(path))
    _stage(store, 1)
    assert _commit(store).reason == "OK"
    assert CounterFile(path).load() == SecurityCounters(1, 1)
    path.write_text("{broken", encoding="utf-8")
    with pytest.raises(ParamError, match="unreadable"):
        _store(CounterFile(path))


def test_every_reason_is_a_dbc_label() -> None:
    from bus_defs import dbc

    for reason in REASONS:
        dbc.enum_value("PARAM_ACK", "REASON", reason)


@pytest.mark.parametrize("jump", [1 << 31, "max", FRESHNESS_WINDOW + 1])
def test_an_authentic_commit_beyond_the_freshness_window_is_stale_and_changes_nothing(tmp_path, jump) -> None:
    """SEC-13: a tuner-signed commit (right MAC) whose freshness value is last + 2**31, 0xFFFFFFFF or
    one beyond FRESHNESS_WINDOW — a tuner fooled by a forged SEC_STATUS — is STALE_FRESHNESS like a
    replay: the counter file is unchanged, nothing is active; so is a SIM_CTRL's; last + 1 and last +
    FRESHNESS_WINDOW are accepted."""
    path = tmp_path / "counters.json"
    store = _store(CounterFile(path))
    _stage(store, 1)
    assert _commit(store, freshness=1000).reason == "OK"
    before, active = path.read_bytes(), _snapshot(store)
    value = 0xFFFFFFFF if jump == "max" else 1000 + jump
    _stage(store, 2, _table_b())
    assert _commit(store, values=_table_b(), freshness=value).reason == "STALE_FRESHNESS"
    assert not store.consume_freshness(value)
    assert path.read_bytes() == before and _snapshot(store) == active and store.freshness == 1000
    assert CounterFile(path).load() == SecurityCounters(1000, 1)
    assert _commit(store, values=_table_b(), freshness=1001).reason == "OK"  # last + 1
    assert _commit(store, values=_table_b(), freshness=1001 + FRESHNESS_WINDOW).reason == "OK"  # last + WINDOW
    assert store.consume_freshness(1001 + 2 * FRESHNESS_WINDOW)
    assert CounterFile(path).load() == SecurityCounters(1001 + 2 * FRESHNESS_WINDOW, 3)
