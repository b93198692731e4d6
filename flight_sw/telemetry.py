"""The fixed-point law's saturation counters as bus telemetry (FSW_TLM_5): pure, no bus, no clock.

The law counts every clamp per signal in its state (:attr:`flight_sw.law_fixed.FixedState.saturations`,
in :data:`flight_sw.law_fixed.SATURATION_SIGNALS` order). Fourteen 16-bit counters do not fit one
classic CAN frame, so the frame carries a digest of them each cycle: the run's total, the signal that
clamped first, the set of signals that have clamped, and this cycle's clamps, each saturating at its
DBC field width. A law without counters (``float64``) gives zeros. Requirements: docs/fsw_process.md.
"""

from __future__ import annotations

from collections.abc import Sequence

from bus_defs import dbc

from .law_fixed import SATURATION_SIGNALS

__all__ = ["SaturationMonitor", "signal_of_first"]

_TOTAL_MAX = int(dbc.signal("FSW_TLM_5", "SAT_TOTAL").maximum)
_CYCLE_MAX = int(dbc.signal("FSW_TLM_5", "SAT_CYCLE").maximum)


def signal_of_first(sat_first: int) -> str | None:
    """The law signal a SAT_FIRST value names (None for 0, NONE)."""
    return None if sat_first == 0 else SATURATION_SIGNALS[sat_first - 1]


class SaturationMonitor:
    """Turns the law's cumulative per-signal clamp counts into the FSW_TLM_5 signals of each cycle."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """A new run (START): no clamp seen."""
        self.counts: tuple[int, ...] = (0,) * len(SATURATION_SIGNALS)
        self.first = 0  # SAT_FIRST: 0 NONE, i + 1 for SATURATION_SIGNALS[i]

    def update(self, counts: Sequence[int] | None) -> dict[str, int]:
        """The FSW_TLM_5 signals (without CYCLE_TAG) after a cycle whose law reported ``counts``
        (cumulative since the run's start, or None for a law that cannot saturate)."""
        now = self.counts if counts is None else tuple(int(c) for c in counts)
        if len(now) != len(SATURATION_SIGNALS):
            raise ValueError(f"expected {len(SATURATION_SIGNALS)} saturation counters, got {len(now)}")
        new = [b - a for a, b in zip(self.counts, now, strict=True)]
        if self.first == 0:
            self.first = next((i + 1 for i, d in enumerate(new) if d > 0), 0)
        self.counts = now
        return {"SAT_TOTAL": min(sum(now), _TOTAL_MAX), "SAT_FIRST": self.first,
                "SAT_MASK": sum(1 << i for i, c in enumerate(now) if c > 0),
                "SAT_CYCLE": min(sum(new), _CYCLE_MAX)}
