"""The fixed-point law's saturation counters as bus telemetry (FSW_TLM_5): pure, no bus, no clock.

The law counts every clamp per signal in its state (:attr:`flight_sw.law_fixed.FixedState.saturations`,
in :data:`flight_sw.law_fixed.SATURATION_SIGNALS` order). Fourteen 16-bit counters do not fit one
classic CAN frame, so the frame carries a digest of them each cycle: the run's total, the signal that
clamped first, the set of signals that have clamped, and this cycle's clamps, each saturating at its
DBC field width. A law without counters (``float64``) gives zeros. Requirements: docs/fsw_process.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from bus_defs import dbc

from .law_fixed import SATURATION_SIGNALS

__all__ = ["SaturationMonitor", "cycle_telemetry", "run_report", "signal_of_first"]

_TOTAL_MAX = int(dbc.signal("FSW_TLM_5", "SAT_TOTAL").maximum)
_CYCLE_MAX = int(dbc.signal("FSW_TLM_5", "SAT_CYCLE").maximum)
_TAG_MOD = dbc.counter_modulus("FSW_TLM_2", "CYCLE_TAG")
_WIDE_MAX = dbc.counter_modulus("FSW_TLM_4", "OVERRUNS") - 1  # 24 bits: saturates past 16.7 million


def cycle_telemetry(mode: int, cmd: Any, rep: Any, out: Any, saturation: dict[str, int],
                    injected: float | None) -> list[tuple[str, dict]]:
    """FSW_TLM_1..6 of cycle ``cmd.cycle`` (and FSW_TLM_MEAS when ``injected``), in sending order:
    ``cmd`` the cycle's :class:`~flight_sw.rate_group.Command`, ``rep`` its
    :class:`~flight_sw.rate_group.CycleReport`, ``out`` the law's outputs (batch member 0),
    ``saturation`` the FSW_TLM_5 signals of :meth:`SaturationMonitor.update`."""
    k = cmd.cycle
    tag = k % _TAG_MOD
    frames = [
        ("FSW_TLM_1", {"FSW_MODE": mode, "MAG_LIM": cmd.mag_limited, "BUCKET_LIM": cmd.bucket_limited,
                       "CYCLE": k, "EXEC_TIME": rep.exec_us}),
        ("FSW_TLM_2", {"CYCLE_TAG": tag, "ATT_ERR": float(out.error[0]), "THETA_LR": float(out.theta_lr[0])}),
        ("FSW_TLM_3", {"CYCLE_TAG": tag, "OMEGA_FB": float(out.omega_fb[0]), "BEND_OUT": float(out.filter_out[0])}),
        ("FSW_TLM_4", {"CYCLE_TAG": tag, "JITTER": rep.jitter_us, "OVERRUNS": min(rep.overruns, _WIDE_MAX)}),
        ("FSW_TLM_5", {"CYCLE_TAG": tag, **saturation}),
        ("FSW_TLM_6", {"CYCLE_TAG": tag, "LATENCY": rep.latency_us, "MAX_EXEC_TIME": rep.max_exec_us}),
    ]
    if injected is not None:
        frames.append(("FSW_TLM_MEAS", {"CYCLE_TAG": tag, "INJ": injected, "LOOP_RETURN": float(out.delta_c[0])}))
    return frames


def run_report(mode: int, version: int, crc: int, cycles: int, overruns: int, refused: dict[str, int],
               saturation: dict[str, int]) -> list[tuple[str, dict]]:
    """FSW_REPORT, FSW_REPORT_2, FSW_REPORT_3 of a run that ended in ``mode`` (RUN or FAULT): the table
    that flew (``version``, ``crc``), the law steps and overruns, what the sensor gate refused
    (``refused``: AUTH_FAIL, CONFLICTS, CTR_JUMPS, saturated) and the last saturation digest."""
    return [("FSW_REPORT", {"FSW_MODE": mode, "TABLE_VERSION": version, "TABLE_CRC": crc}),
            ("FSW_REPORT_2", {"CYCLES": min(cycles, 65535), "OVERRUNS": min(overruns, 255), **refused}),
            ("FSW_REPORT_3", saturation or {"SAT_TOTAL": 0, "SAT_FIRST": 0, "SAT_MASK": 0, "SAT_CYCLE": 0})]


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
