"""The flight software's persisted security counters: the last accepted freshness value and the
active table's version (docs/security.md).

Both only ever grow (a table version may go back only through an authenticated ROLLBACK commit), and
both survive RESET and a restart of the process: :class:`CounterFile` keeps them in a small JSON file,
written atomically (temporary file, ``fsync``, ``rename``) before the commit that moved them is
acknowledged. Without a file (unit tests) they live in memory only. The file is the bus-wide counter
store, :class:`bus_defs.freshness.CounterStore` (the plant's freshness file is the same store).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

from bus_defs.freshness import FRESHNESS_MAX, CounterStore, state_path

from .errors import ParamError

__all__ = ["ENV_STATE_FILE", "CounterFile", "SecurityCounters", "default_state_path"]

#: Environment variable naming the counter file.
ENV_STATE_FILE: Final = "ACLDT_FSW_STATE"
VERSION_MAX: Final = 0xFFFF


def default_state_path() -> Path:
    """``$ACLDT_FSW_STATE``, else ``fsw_counters.json`` where the state lives (:mod:`bus_defs.state`)."""
    return state_path("fsw_counters.json", ENV_STATE_FILE)


@dataclass(frozen=True)
class SecurityCounters:
    """:ivar freshness: the last accepted FRESHNESS (0: none yet). :ivar version: the active (or
    last active) table's TABLE_VERSION (0: none yet)."""

    freshness: int = 0
    version: int = 0


def _counter_file_damaged(path: Path, why: str) -> ParamError:
    if why.startswith("is unreadable"):
        # never start from zero silently: that would re-open every recorded commit to replay
        return ParamError(f"flight-software counter file {path} {why}; it must not be reset by hand: restore it, "
                          "or remove it together with re-keying the bench (`acldt key init` on a new key file)")
    return ParamError(f"flight-software counter file {path} {why}")


class CounterFile:
    """Load and store :class:`SecurityCounters`; ``path=None`` keeps them in memory only."""

    def __init__(self, path: Path | None) -> None:
        self._store = CounterStore(path, {"freshness": FRESHNESS_MAX, "version": VERSION_MAX}, _counter_file_damaged)
        self.path = self._store.path

    def load(self) -> SecurityCounters:
        values = self._store.load()
        return SecurityCounters(values["freshness"], values["version"])

    def store(self, counters: SecurityCounters) -> None:
        self._store.store({"freshness": counters.freshness, "version": counters.version})
