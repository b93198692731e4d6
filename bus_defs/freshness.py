"""The one store of persisted security counters (docs/security.md): a node's last accepted freshness
value (both nodes) and, for the flight software, its active table's version.

:class:`CounterStore` keeps named non-negative integers in a small JSON object file, written with
(:func:`bus_defs.mailbox.post_json`: temporary file, ``fsync``, rename, ``fsync`` of the folder)
before the caller acts on them; ``path=None`` keeps them in memory only (unit tests). A missing file
is all zeros; a file that cannot be read, lacks a counter or holds one out of its range is never
taken as zero (that would re-open every recorded command to replay): the caller's ``unreadable``
error is raised, with its own message. Both :class:`bus_defs.secoc.LastFreshness` (the plant, the
tuner's side of run control) and :class:`flight_sw.freshness.CounterFile` are this store;
:func:`in_window` is the one freshness rule of every receiver (:data:`FRESHNESS_WINDOW`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Final

from .mailbox import post_json
from .state import state_file

__all__ = ["FRESHNESS_MAX", "FRESHNESS_WINDOW", "CounterStore", "in_window", "state_path"]

#: FRESHNESS is a 32-bit unsigned field on the bus.
FRESHNESS_MAX: Final = 0xFFFFFFFF
#: How far ahead of the last accepted value a receiver accepts a freshness value (docs/security.md,
#: "Freshness window"): far more than any gap a genuine sender skips between two of its messages
#: (values used by the other receiver, a few refused attempts), tiny against 2**32, so that one
#: authentic but absurd jump (a tuner fooled by a forged SEC_STATUS of 0xFFFFFFFE) is refused and can
#: never use the counter up.
FRESHNESS_WINDOW: Final = 1 << 16


def in_window(last: int, value: int) -> bool:
    """True if ``value`` may follow the last accepted freshness value ``last``: above it, at most
    :data:`FRESHNESS_WINDOW` ahead, and a 32-bit value."""
    return last < value <= min(last + FRESHNESS_WINDOW, FRESHNESS_MAX)


def state_path(name: str, env_var: str | None = None) -> Path:
    """Where the bench keeps persisted state: ``$<env_var>`` if it is set, else the checkout's (or
    ``$ACLDT_STATE_DIR``'s) ``<name>``, else ``$XDG_STATE_HOME/acldt/<name>`` (:mod:`bus_defs.state`)."""
    return state_file(name, env_var)


def _default_error(path: Path, why: str) -> Exception:
    return ValueError(f"counter file {path} {why}")


class CounterStore:
    """Counters ``limits`` (name → largest value) in the JSON file ``path`` (``None``: memory only).

    ``unreadable(path, why)`` makes the exception for a damaged file; ``why`` is ``"is unreadable
    (<reason>)"`` or ``"holds values out of range"``.
    """

    def __init__(self, path: str | Path | None, limits: Mapping[str, int],
                 unreadable: Callable[[Path, str], Exception] = _default_error) -> None:
        self.path = Path(path) if path is not None else None
        self.limits = dict(limits)
        self.unreadable = unreadable

    def load(self) -> dict[str, int]:
        """The stored counters (all 0 without a file); raises ``unreadable(...)`` for a damaged one."""
        if self.path is None or not self.path.exists():
            return dict.fromkeys(self.limits, 0)
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
            values = {name: int(data[name]) for name in self.limits}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise self.unreadable(self.path, f"is unreadable ({exc})") from None
        if not all(0 <= values[name] <= top for name, top in self.limits.items()):
            raise self.unreadable(self.path, "holds values out of range")
        return values

    def store(self, values: Mapping[str, int]) -> None:
        """Write every counter (on disk when this returns; the folder is made, private, if need be)."""
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        post_json(self.path, {name: int(values[name]) for name in self.limits})
