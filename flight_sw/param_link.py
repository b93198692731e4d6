"""The parameter upload's frames, pure (no bus): PARAM_SET, PARAM_COMMIT + PARAM_AUTH in, PARAM_ACK out.

:class:`ParamLink` turns the decoded signals of the upload frames into calls of
:class:`~flight_sw.param_store.ParamStore` and its answers into the signals of PARAM_ACK; the node
(:mod:`flight_sw.node`) binds the frames to it (its input ports) and sends what it answers.
Requirements: docs/fsw_process.md.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

from bus_defs import dbc

from .param_store import REASONS, ParamStore

__all__ = ["ParamLink", "ack_signals"]

log = logging.getLogger("flight_sw.node")

_REASON = {name: dbc.enum_value("PARAM_ACK", "REASON", name) for name in REASONS}
_ACK_OF_SET = dbc.enum_value("PARAM_ACK", "ACK_OF", "SET")
_ACK_OF_COMMIT = dbc.enum_value("PARAM_ACK", "ACK_OF", "COMMIT")


def ack_signals(of: int, index: int, txn: int, reason: str, crc: int = 0) -> dict:
    """PARAM_ACK: the answer ``reason`` (a PARAM_ACK.REASON label) to a SET or COMMIT."""
    return {"REASON": _REASON[reason], "ACK": int(reason == "OK"), "ACK_OF": of,
            "PARAM_INDEX": index, "PARAM_TXN": txn & 0xFF, "TABLE_CRC": crc}


class ParamLink:
    """The upload frames of one flight software over its :class:`ParamStore`."""

    def __init__(self, store: ParamStore) -> None:
        self.store = store
        self.pending_commit: dict | None = None  # PARAM_COMMIT awaiting its PARAM_AUTH

    def set(self, v: Mapping, *, in_standby: bool) -> dict:
        """PARAM_SET: stage one value; the PARAM_ACK signals."""
        txn, index = int(v["PARAM_TXN"]), int(v["PARAM_INDEX"])
        reason = self.store.set(txn, index, float(v[dbc.param_signal(index)]), in_standby=in_standby)
        return ack_signals(_ACK_OF_SET, index, txn, reason)

    def commit(self, v: Mapping) -> None:
        """PARAM_COMMIT: kept until its PARAM_AUTH."""
        self.pending_commit = dict(v)

    def auth(self, mac: int, *, in_standby: bool) -> tuple[dict, bool, int] | None:
        """PARAM_AUTH: answer the PARAM_COMMIT just before it (a lone PARAM_AUTH is ignored: None);
        (the PARAM_ACK signals, whether the table is now active, the commit's freshness value: the
        answer's authenticator is bound to it)."""
        c, self.pending_commit = self.pending_commit, None
        if c is None:
            return None
        res = self.store.commit(int(c["PARAM_COUNT"]), freshness=int(c["FRESHNESS"]),
                                version=int(c["TABLE_VERSION"]), rollback=bool(c["ROLLBACK"]), mac=mac,
                                in_standby=in_standby)
        if res.reason == "OK":
            log.info("fsw: parameter table 0x%08X (version %d, txn %d) active", res.crc, self.store.version, res.txn)
        elif res.reason in ("NOT_AUTHENTICATED", "STALE_FRESHNESS", "ROLLBACK"):
            log.warning("fsw: parameter commit refused: %s", res.reason)
        return ack_signals(_ACK_OF_COMMIT, 0, res.txn, res.reason, res.crc), res.reason == "OK", int(c["FRESHNESS"])
