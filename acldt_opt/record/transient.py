"""The in-process transient's per-cycle histories as Rerun time series.

Entities (degrees, one series each) under ``/transient``, grouped as a control engineer reads them:
``alpha/{alpha,alpha_w}``, ``actuator/{delta,delta_c,limit_pos,limit_neg}``, ``attitude/{theta,
theta_m}``, ``load_relief/{theta_lr,dv_n}``, ``rate/omega_fb``, ``error/error``, ``bending/q1..q7``
(ft), on the timelines ``sim_time`` (t_k) and ``cycle`` (k).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

import numpy as np

from plant_sim.eom import N_MODES

from ..analysis.transient import RAD2DEG, TransientResult

#: history signal → (entity under /transient, unit, scale from the history's unit)
LAYOUT: Final[Mapping[str, tuple[str, str, float]]] = {
    "alpha": ("alpha/alpha", "deg", RAD2DEG),
    "alpha_w": ("alpha/alpha_w", "deg", RAD2DEG),
    "delta": ("actuator/delta", "deg", RAD2DEG),
    "delta_c": ("actuator/delta_c", "deg", RAD2DEG),
    "delta_m": ("actuator/delta_m", "deg", RAD2DEG),
    "theta": ("attitude/theta", "deg", RAD2DEG),
    "theta_m": ("attitude/theta_m", "deg", RAD2DEG),
    "gamma": ("attitude/gamma", "deg", RAD2DEG),
    "error": ("attitude/error", "deg", RAD2DEG),
    "theta_lr": ("load_relief/theta_lr", "deg", RAD2DEG),
    "dv_n": ("load_relief/dv_n", "ft/s", 1.0),
    "omega_fb": ("rate/omega_fb", "deg", RAD2DEG),
    **{f"q{i}": (f"bending/q{i}", "ft", 1.0) for i in range(1, N_MODES + 1)},
}
ROOT: Final = "/transient"


def entity(signal: str, root: str = ROOT) -> str:
    """The entity path of history ``signal``."""
    return f"{root}/{LAYOUT[signal][0]}"


def series_in_units(result: TransientResult, signal: str, member: int = 0) -> np.ndarray:
    """History ``signal`` of batch member ``member`` in the recording's unit."""
    return np.asarray(result.history[signal][:, member], dtype=float) * LAYOUT[signal][2]


def log_transient(rec: Any, result: TransientResult, *, delta_limit_rad: float, member: int = 0,
                  root: str = ROOT) -> None:
    """Send every recorded history of ``result`` (one ``send_columns`` per signal) and the ±δ limit."""
    import rerun as rr

    t = np.asarray(result.t, dtype=float)
    n = len(t)
    period = float(t[1] - t[0]) if n > 1 else 0.01
    cycles = np.rint(t / period).astype(np.int64)
    index = [rr.TimeColumn("cycle", sequence=cycles), rr.TimeColumn("sim_time", duration=t)]
    for signal in result.history:
        if signal not in LAYOUT:
            continue
        path = entity(signal, root)
        rec.log(path, rr.SeriesLines(names=f"{signal} [{LAYOUT[signal][1]}]"), static=True)
        rr.send_columns(path, indexes=index,
                        columns=rr.Scalars.columns(scalars=series_in_units(result, signal, member)),
                        recording=rec)
    lim = delta_limit_rad * RAD2DEG
    for name, value in (("limit_pos", lim), ("limit_neg", -lim)):
        path = f"{root}/actuator/{name}"
        rec.log(path, rr.SeriesLines(names=f"{'+' if value > 0 else '-'}{lim:g} deg limit", colors=[200, 40, 40],
                                     widths=1.0), static=True)
        rr.send_columns(path, indexes=[rr.TimeColumn("cycle", sequence=cycles[[0, -1]]),
                                       rr.TimeColumn("sim_time", duration=t[[0, -1]])],
                        columns=rr.Scalars.columns(scalars=np.full(2, value)), recording=rec)
