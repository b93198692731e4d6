"""What an observer of the bus saw, against what the bench sent (docs/vcan.md, "Observers").

The bench's count: every 10 ms frame of the DBC is sent once a cycle (FSW_TLM_MEAS only in a
loop-measurement run), so a run of N cycles puts N of each on the bus; the interface's
``tx_packets`` (:func:`acldt_opt.bus_host.observe.tx_packets`) counts every frame. An observer — the
candump of ``acldt sil --candump``, ``acldt record`` — counts what it received per identifier
(:class:`FrameCounter`, :func:`capture_counts`) and says how it compares (:func:`completeness`,
:func:`describe`).
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Any

from bus_defs import dbc

__all__ = ["FrameCounter", "capture_counts", "completeness", "cyclic_frames", "describe"]

#: sent only in a loop-measurement run (docs/measure.md): expected only when some were seen
_MEASUREMENT_ONLY = ("FSW_TLM_MEAS",)
_LINE = re.compile(rb"^\(\S+\) \S+ ([0-9A-Fa-f]{3,8})#")


def cyclic_frames(measurement: bool = True) -> tuple[str, ...]:
    """Every 10 ms frame of the DBC (each sent once a cycle), in DBC order (``measurement=False``: but
    those only a loop-measurement run sends)."""
    return tuple(n for n in dbc.frame_names()
                 if dbc.cycle_time(n) == 0.010 and (measurement or n not in _MEASUREMENT_ONLY))


class FrameCounter:
    """A python-can listener (a callable) that counts the frames it is given, per identifier."""

    def __init__(self) -> None:
        self.by_id: Counter[int] = Counter()

    def __call__(self, msg: Any) -> None:
        self.by_id[msg.arbitration_id] += 1

    @property
    def total(self) -> int:
        """Frames counted."""
        return sum(self.by_id.values())


def capture_counts(path: str | Path) -> Counter[int]:
    """Frames per identifier of a ``candump -L`` capture (lines that are not frames are skipped)."""
    counts: Counter[int] = Counter()
    with open(path, "rb") as f:
        for line in f:
            m = _LINE.match(line)
            if m:
                counts[int(m.group(1), 16)] += 1
    return counts


def completeness(by_id: Counter[int], cycles: int) -> dict[str, Any]:
    """Each 10 ms frame seen against the ``cycles`` the bench ran (one of each a cycle): ``{"cycles",
    "seen": {name: count}, "missing": {name: cycles - count} (only those short), "complete"}``."""
    seen = {}
    for name in cyclic_frames():
        n = by_id.get(dbc.frame_id(name), 0)
        if name in _MEASUREMENT_ONLY and n == 0:
            continue
        seen[name] = n
    missing = {name: cycles - n for name, n in seen.items() if n < cycles}
    return {"cycles": cycles, "seen": seen, "missing": missing, "complete": not missing}


def describe(result: dict[str, Any]) -> str:
    """One phrase: ``every 10 ms frame 500 of 500`` or the frames short, worst first."""
    cycles = result["cycles"]
    if result["complete"]:
        return f"every 10 ms frame {cycles} of {cycles} ({len(result['seen'])} frames)"
    worst = sorted(result["missing"].items(), key=lambda kv: -kv[1])
    shown = ", ".join(f"{name} {result['seen'][name]} of {cycles}" for name, _ in worst[:4])
    more = f" and {len(worst) - 4} more" if len(worst) > 4 else ""
    return f"FRAMES LOST: {shown}{more}"
