"""The flight software's persisted security counters: the last accepted freshness value and the
active table's version (docs/security.md).

Both only ever grow (a table version may go back only through an authenticated ROLLBACK commit), and
both survive RESET and a restart of the process: :class:`CounterFile` keeps them in a small JSON file,
written atomically (temporary file, ``fsync``, ``rename``) before the commit that moved them is
acknowledged. Without a file (unit tests) they live in memory only.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from .errors import ParamError

__all__ = ["ENV_STATE_FILE", "CounterFile", "SecurityCounters", "default_state_path"]

#: Environment variable naming the counter file.
ENV_STATE_FILE: Final = "ACLDT_FSW_STATE"
FRESHNESS_MAX: Final = 0xFFFFFFFF


def default_state_path() -> Path:
    """``$ACLDT_FSW_STATE``, else ``$XDG_STATE_HOME/acldt/fsw_counters.json`` (``~/.local/state/...``)."""
    if os.environ.get(ENV_STATE_FILE):
        return Path(os.environ[ENV_STATE_FILE])
    base = Path(os.environ["XDG_STATE_HOME"]) if os.environ.get("XDG_STATE_HOME") else Path.home() / ".local" / "state"
    return base / "acldt" / "fsw_counters.json"


@dataclass(frozen=True)
class SecurityCounters:
    """:ivar freshness: the last accepted FRESHNESS (0: none yet). :ivar version: the active (or
    last active) table's TABLE_VERSION (0: none yet)."""

    freshness: int = 0
    version: int = 0


class CounterFile:
    """Load and store :class:`SecurityCounters`; ``path=None`` keeps them in memory only."""

    def __init__(self, path: Path | None) -> None:
        self.path = Path(path) if path is not None else None

    def load(self) -> SecurityCounters:
        if self.path is None or not self.path.exists():
            return SecurityCounters()
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
            counters = SecurityCounters(int(data["freshness"]), int(data["version"]))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            # never start from zero silently: that would re-open every recorded commit to replay
            raise ParamError(f"flight-software counter file {self.path} is unreadable ({exc}); "
                             "it must not be reset by hand: restore it, or remove it together with "
                             "re-keying the bench (`acldt key init` on a new key file)") from None
        if not (0 <= counters.freshness <= FRESHNESS_MAX and 0 <= counters.version <= 0xFFFF):
            raise ParamError(f"flight-software counter file {self.path} holds values out of range")
        return counters

    def store(self, counters: SecurityCounters) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump({"freshness": counters.freshness, "version": counters.version}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
