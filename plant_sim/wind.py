"""The design wind: a wind-induced angle of attack that ramps up and back down (spec §4)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .schema import param


@dataclass(frozen=True)
class RampWind:
    """α_w(t): 0 → ``peak_deg`` over ``rise_s``, back to 0 over ``fall_s``, then 0."""

    peak_deg: float = param(-20.0, 20.0, "deg", "peak wind angle of attack")
    rise_s: float = param(1e-3, 100.0, "s", "ramp-up duration")
    fall_s: float = param(1e-3, 100.0, "s", "ramp-down duration")

    def alpha_w(self, t: float) -> float:
        """Wind angle of attack in radians at time ``t`` (s)."""
        peak = self.peak_deg * math.pi / 180.0
        if t <= 0.0:
            return 0.0
        if t <= self.rise_s:
            return peak * t / self.rise_s
        t2 = t - self.rise_s
        if t2 <= self.fall_s:
            return peak * (1.0 - t2 / self.fall_s)
        return 0.0

    @property
    def duration_s(self) -> float:
        """How long the ramp lasts, up and down (s)."""
        return self.rise_s + self.fall_s


DESIGN_WIND = RampWind(peak_deg=1.0, rise_s=2.5, fall_s=2.5)
"""The study's transient: 0 → 1° over 2.5 s, back to 0 over 2.5 s (a 5 s run)."""
