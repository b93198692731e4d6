"""The flight software's parameter store without any bus: staging, every ACK reason, commits.

Requirements: docs/fsw_process.md (FSWP-5, FSWP-6).
"""

from __future__ import annotations

import numpy as np
import pytest

from bus_defs.dbc import param_table_crc
from flight_sw import law
from flight_sw.param_store import REASONS, ParamStore
from flight_sw.params import PARAMS, default_table
from flight_sw.upload import BENCH_KEY, commit_mac

T = 0.01


def _f32(v: float) -> float:
    return float(np.float32(v))


VALUES = [_f32(getattr(default_table(), p.name)) for p in PARAMS]
CRC = param_table_crc(VALUES)


def _store() -> ParamStore:
    return ParamStore(BENCH_KEY, lambda t: law.design(t, T))


def _stage(store: ParamStore, txn: int, values=VALUES, skip: int | None = None) -> None:
    for i, v in enumerate(values):
        if i != skip:
            assert store.set(txn, i, v, in_standby=True) == "OK"


def _commit(store: ParamStore, txn: int, count: int = len(PARAMS), crc: int = CRC, *,
            in_standby: bool = True, mac: int | None = None):
    mac = commit_mac(BENCH_KEY, txn, count, crc) if mac is None else mac
    return store.commit(count, crc, mac, in_standby=in_standby)


def _unchanged(store: ParamStore, before: tuple) -> bool:
    return (store.active, store.active_crc, store.active_txn, store.coeffs) == before


def _snapshot(store: ParamStore) -> tuple:
    return store.active, store.active_crc, store.active_txn, store.coeffs


def test_a_complete_authenticated_commit_becomes_active() -> None:
    store = _store()
    assert store.active is None and store.coeffs is None
    _stage(store, 3)
    res = _commit(store, 3)
    assert (res.reason, res.txn, res.crc) == ("OK", 3, CRC)
    assert store.active_crc == CRC and store.active_txn == 3 and store.coeffs is not None
    assert store.active.k_f == VALUES[0]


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
    assert _commit(store, 1).reason == "OK"
    before, staged = _snapshot(store), dict(store.staged)
    assert store.set(2, 0, 2.0, in_standby=False) == "NOT_IN_STANDBY"
    assert store.staged == staged and store.staged_txn == 1  # not even a new transaction
    res = _commit(store, 1, in_standby=False)
    assert res.reason == "NOT_IN_STANDBY" and res.crc == CRC
    assert _unchanged(store, before)


def test_every_commit_refusal_leaves_the_active_table_alone() -> None:
    store = _store()
    _stage(store, 1)
    assert _commit(store, 1).reason == "OK"
    before = _snapshot(store)
    other = list(VALUES)
    other[0] = _f32(2.5)
    other_crc = param_table_crc(other)
    _stage(store, 2, other, skip=len(PARAMS) - 1)
    res = _commit(store, 2, crc=other_crc)
    assert (res.reason, res.crc) == ("INCOMPLETE_TABLE", 0)
    assert store.set(2, len(PARAMS) - 1, other[-1], in_standby=True) == "OK"
    assert _commit(store, 2, count=len(PARAMS) - 1, crc=other_crc).reason == "INCOMPLETE_TABLE"
    res = _commit(store, 2, crc=other_crc ^ 1)
    assert (res.reason, res.crc) == ("BAD_CRC", other_crc)  # the answer carries the staged CRC
    assert _commit(store, 2, crc=other_crc, mac=0).reason == "NOT_AUTHENTICATED"
    wrong_txn = commit_mac(BENCH_KEY, 1, len(PARAMS), other_crc)  # the MAC of an older transaction
    assert _commit(store, 2, crc=other_crc, mac=wrong_txn).reason == "NOT_AUTHENTICATED"
    assert _unchanged(store, before)
    assert _commit(store, 2, crc=other_crc).reason == "OK"
    assert store.active_crc == other_crc and store.active_txn == 2


def test_commit_checks_in_order_standby_mac_completeness_crc() -> None:
    store = _store()
    _stage(store, 1, skip=0)
    assert _commit(store, 1, crc=CRC ^ 1, mac=0, in_standby=False).reason == "NOT_IN_STANDBY"
    assert _commit(store, 1, crc=CRC ^ 1, mac=0).reason == "NOT_AUTHENTICATED"
    assert _commit(store, 1, crc=CRC ^ 1).reason == "INCOMPLETE_TABLE"
    store.set(1, 0, VALUES[0], in_standby=True)
    assert _commit(store, 1, crc=CRC ^ 1).reason == "BAD_CRC"


def test_a_new_transaction_restarts_the_staged_table() -> None:
    store = _store()
    _stage(store, 1)
    assert store.set(2, 0, VALUES[0], in_standby=True) == "OK"
    assert store.staged == {0: VALUES[0]} and store.staged_txn == 2
    assert _commit(store, 2).reason == "INCOMPLETE_TABLE"
    assert store.active is None


def test_a_commit_with_nothing_staged_is_incomplete() -> None:
    res = _commit(_store(), 0)
    assert (res.reason, res.txn, res.crc) == ("INCOMPLETE_TABLE", 0, 0)


def test_a_table_the_design_refuses_is_out_of_range() -> None:
    def refuse(_table):
        raise ValueError("unstable filter")

    store = ParamStore(BENCH_KEY, refuse)
    _stage(store, 1)
    assert _commit(store, 1).reason == "OUT_OF_RANGE"
    assert store.active is None and store.active_crc == 0


def test_every_reason_is_a_dbc_label() -> None:
    from bus_defs import dbc

    for reason in REASONS:
        dbc.enum_value("PARAM_ACK", "REASON", reason)
