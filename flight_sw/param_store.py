"""The parameter store of the flight software, pure: staging, commit validation, the active table.

Modelled on F Prime's ``Svc/PrmDb``: parameters are declared once (:mod:`flight_sw.params`); an
upload stages values per transaction (PARAM_SET), a commit (PARAM_COMMIT) validates the whole staged
table and makes it active, and every answer is an ACK reason — the labels of the DBC's
``PARAM_ACK.REASON``. No bus here: the node (:mod:`flight_sw.node`) decodes the frames into calls
and the answers into PARAM_ACK frames.

* SET: refused NOT_IN_STANDBY (nothing staged or unstaged); a new transaction id starts a new staged
  table; then BAD_INDEX / NOT_FINITE / OUT_OF_RANGE (the slot is unstaged) or OK (staged).
* COMMIT (PARAM_COMMIT + PARAM_AUTH), checked in this order: NOT_IN_STANDBY, INCOMPLETE_TABLE
  (count ≠ the table's size or a slot missing), NOT_AUTHENTICATED (the 64-bit MAC of
  :mod:`flight_sw.upload` over freshness, version, count, rollback flag and the staged values),
  STALE_FRESHNESS (FRESHNESS not above the last accepted one — a replay — or more than
  :data:`bus_defs.freshness.FRESHNESS_WINDOW` above it: nothing is used up), ROLLBACK (TABLE_VERSION not
  above the active one without the ROLLBACK flag), OUT_OF_RANGE (the table as a whole or the law's
  design refuses it), else OK: the staged table becomes active.
* An authenticated, fresh commit consumes its freshness value whatever follows (so it can never be
  replayed); the counters (:mod:`flight_sw.freshness`) are stored before the answer.
* A refusal never changes the active table, its CRC, its version or its transaction id.

Requirements: docs/fsw_process.md.
"""

from __future__ import annotations

import hmac
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

from bus_defs.dbc import param_table_crc
from bus_defs.freshness import in_window
from bus_defs.secoc import KeySource, key_of

from .freshness import CounterFile, SecurityCounters
from .params import PARAMS, ParamError, ParamTable, check_value, make_table
from .upload import commit_mac

__all__ = ["REASONS", "CommitResult", "ParamStore"]

#: Every answer of the store (labels of PARAM_ACK.REASON).
REASONS: Final = ("OK", "BAD_INDEX", "OUT_OF_RANGE", "NOT_FINITE", "NOT_IN_STANDBY", "INCOMPLETE_TABLE",
                  "STALE_FRESHNESS", "NOT_AUTHENTICATED", "ROLLBACK")


@dataclass(frozen=True)
class CommitResult:
    """The answer to a commit: the reason, the staged transaction id, the CRC computed over the staged
    table (0 when it is incomplete)."""

    reason: str
    txn: int
    crc: int


class ParamStore:
    """Staged and active parameter tables.

    :param key: the commit key (:func:`flight_sw.upload.resolve_key`), or the node's key ring
        (:class:`bus_defs.keyring.KeyRing`: its current key at each commit).
    :param design: the law's design of one table (e.g. ``lambda t: law.design(t, T)``); it may refuse
        a table with :class:`ValueError` (OUT_OF_RANGE). Its result is kept as :attr:`coeffs`.
    :param counters: where the freshness value and the table version persist (default: memory).
    """

    def __init__(self, key: bytes | KeySource, design: Callable[[ParamTable], Any],
                 counters: CounterFile | None = None) -> None:
        if not key:
            raise ValueError("the parameter store needs a commit key")
        self._key = key
        self.design = design
        self.counter_file = counters if counters is not None else CounterFile(None)
        self.counters: SecurityCounters = self.counter_file.load()
        self.active: ParamTable | None = None
        self.active_crc = 0
        self.active_txn = 0
        self.coeffs: Any = None
        self.staged: dict[int, float] = {}
        self.staged_txn: int | None = None

    key = property(lambda self: key_of(self._key), doc="the commit key now (a key ring's current one)")

    def set(self, txn: int, index: int, value: float, *, in_standby: bool) -> str:
        """Stage parameter ``index`` = ``value`` in transaction ``txn``; return the ACK reason."""
        if not in_standby:
            return "NOT_IN_STANDBY"
        if txn != self.staged_txn:  # a new transaction starts a new staged table
            self.staged = {}
            self.staged_txn = txn
        reason = _check(index, value)
        if reason == "OK":
            self.staged[index] = value
        else:
            self.staged.pop(index, None)
        return reason

    @property
    def freshness(self) -> int:
        """The last accepted FRESHNESS (persisted)."""
        return self.counters.freshness

    @property
    def version(self) -> int:
        """TABLE_VERSION of the active (or last active) table (persisted)."""
        return self.counters.version

    def commit(self, count: int, *, freshness: int, version: int, rollback: bool, mac: int,
               in_standby: bool) -> CommitResult:
        """Validate the staged table against the commit; activate it on OK (see the module doc)."""
        txn = self.staged_txn if self.staged_txn is not None else 0
        complete = count == len(PARAMS) and set(self.staged) == set(range(count))
        values = [self.staged[i] for i in range(count)] if complete else []
        computed = param_table_crc(values) if complete else 0
        if not in_standby:
            reason = "NOT_IN_STANDBY"
        elif not complete:
            reason = "INCOMPLETE_TABLE"
        elif not hmac.compare_digest(
                mac.to_bytes(8, "big", signed=False) if 0 <= mac < 1 << 64 else b"",
                commit_mac(self.key, freshness=freshness, version=version, count=count, rollback=rollback,
                           values=values).to_bytes(8, "big")):
            reason = "NOT_AUTHENTICATED"
        elif not in_window(self.counters.freshness, freshness):  # a replay, or a jump beyond the window
            reason = "STALE_FRESHNESS"
        else:
            # authentic and fresh: the freshness value is used up, whatever the answer
            self._store(SecurityCounters(freshness, self.counters.version))
            if version <= self.counters.version and not rollback:
                reason = "ROLLBACK"
            else:
                try:
                    table = make_table({PARAMS[i].name: self.staged[i] for i in range(count)})
                    coeffs = self.design(table)
                    reason = "OK"
                except (ParamError, ValueError):
                    reason = "OUT_OF_RANGE"
        if reason == "OK":
            self._store(SecurityCounters(freshness, version))
            self.active, self.coeffs = table, coeffs
            self.active_crc, self.active_txn = computed, txn
        return CommitResult(reason, txn, computed)

    def consume_freshness(self, freshness: int) -> bool:
        """Another authenticated message (a SIM_CTRL) used ``freshness``: True (stored) if above the
        last accepted one and within :data:`bus_defs.freshness.FRESHNESS_WINDOW` of it — one counter
        for every message of the tuner. Outside the window nothing changes."""
        if not in_window(self.counters.freshness, freshness):
            return False
        self._store(SecurityCounters(freshness, self.counters.version))
        return True

    def _store(self, counters: SecurityCounters) -> None:
        self.counter_file.store(counters)  # first on disk, then in force
        self.counters = counters


def _check(index: int, value: float) -> str:
    if not 0 <= index < len(PARAMS):
        return "BAD_INDEX"
    if not math.isfinite(value):
        return "NOT_FINITE"
    try:
        check_value(PARAMS[index].name, value)
    except ParamError:
        return "OUT_OF_RANGE"
    return "OK"
