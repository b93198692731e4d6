"""The parameter store of the flight software, pure: staging, commit validation, the active table.

Modelled on F Prime's ``Svc/PrmDb``: parameters are declared once (:mod:`flight_sw.params`); an
upload stages values per transaction (PARAM_SET), a commit (PARAM_COMMIT) validates the whole staged
table and makes it active, and every answer is an ACK reason — the labels of the DBC's
``PARAM_ACK.REASON``. No bus here: the node (:mod:`flight_sw.node`) decodes the frames into calls
and the answers into PARAM_ACK frames.

* SET: refused NOT_IN_STANDBY (nothing staged or unstaged); a new transaction id starts a new staged
  table; then BAD_INDEX / NOT_FINITE / OUT_OF_RANGE (the slot is unstaged) or OK (staged).
* COMMIT, checked in this order: NOT_IN_STANDBY, NOT_AUTHENTICATED (MAC of :mod:`flight_sw.upload`
  over the staged transaction id), INCOMPLETE_TABLE (count ≠ the table's size or a slot missing),
  BAD_CRC (CRC-32 of the staged binary32 values ≠ the commit's), OUT_OF_RANGE (the table as a whole
  or the law's design refuses it), else OK: the staged table becomes active.
* A refusal never changes the active table, its CRC or its transaction id.

Requirements: docs/fsw_process.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

from bus_defs.dbc import param_table_crc

from .params import PARAMS, ParamError, ParamTable, check_value, make_table
from .upload import commit_mac

__all__ = ["REASONS", "CommitResult", "ParamStore"]

#: Every answer of the store (labels of PARAM_ACK.REASON).
REASONS: Final = ("OK", "BAD_INDEX", "OUT_OF_RANGE", "NOT_FINITE", "NOT_IN_STANDBY", "INCOMPLETE_TABLE",
                  "BAD_CRC", "NOT_AUTHENTICATED")


@dataclass(frozen=True)
class CommitResult:
    """The answer to a commit: the reason, the staged transaction id, the CRC computed over the staged
    table (0 when it is incomplete)."""

    reason: str
    txn: int
    crc: int


class ParamStore:
    """Staged and active parameter tables.

    :param key: the commit key (:func:`flight_sw.upload.key_from_env`).
    :param design: the law's design of one table (e.g. ``lambda t: law.design(t, T)``); it may refuse
        a table with :class:`ValueError` (OUT_OF_RANGE). Its result is kept as :attr:`coeffs`.
    """

    def __init__(self, key: bytes, design: Callable[[ParamTable], Any]) -> None:
        self.key = key
        self.design = design
        self.active: ParamTable | None = None
        self.active_crc = 0
        self.active_txn = 0
        self.coeffs: Any = None
        self.staged: dict[int, float] = {}
        self.staged_txn: int | None = None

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

    def commit(self, count: int, crc: int, mac: int, *, in_standby: bool) -> CommitResult:
        """Validate the staged table against the commit's count, CRC and MAC; activate it on OK."""
        txn = self.staged_txn if self.staged_txn is not None else 0
        complete = count == len(PARAMS) and set(self.staged) == set(range(count))
        computed = param_table_crc([self.staged[i] for i in range(count)]) if complete else 0
        if not in_standby:
            reason = "NOT_IN_STANDBY"
        elif mac != commit_mac(self.key, txn, count, crc):
            reason = "NOT_AUTHENTICATED"
        elif not complete:
            reason = "INCOMPLETE_TABLE"
        elif computed != crc:
            reason = "BAD_CRC"
        else:
            try:
                table = make_table({PARAMS[i].name: self.staged[i] for i in range(count)})
                coeffs = self.design(table)
                reason = "OK"
            except (ParamError, ValueError):
                reason = "OUT_OF_RANGE"
        if reason == "OK":
            self.active, self.coeffs = table, coeffs
            self.active_crc, self.active_txn = computed, txn
        return CommitResult(reason, txn, computed)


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
