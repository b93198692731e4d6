"""The in-process transient's per-cycle histories as Rerun time series.

Entities under ``/transient`` (one series each, in the recordings' display units: angles in degrees,
``dv_n`` in ft/s, the bending coordinates in ft), grouped as a control engineer reads them:
``alpha/{alpha,alpha_w}``, ``actuator/{delta,delta_c,delta_m,limit_pos,limit_neg}``,
``attitude/{theta,theta_m,gamma,error}``, ``load_relief/{theta_lr,dv_n}``, ``rate/omega_fb``,
``bending/q1..q7``, on the timelines ``sim_time`` (t_k) and ``cycle`` (k). Each signal in its colour
(:mod:`.signals`); beside a bench's bus recording, in the model's shade.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

import numpy as np

from bus_defs.recorder import display_unit
from plant_sim.eom import N_MODES

from ..analysis.transient import TransientResult
from .signals import COLOR, LIMIT, MODEL_WIDTH, model_color

_DEG, _FT_S, _FT = display_unit("rad"), display_unit("ft/s"), display_unit("ft")
#: history signal → (entity under /transient, unit, scale from the history's unit): the history's SI-like
#: units (rad, ft/s, ft, as the DBC's) shown by the one unit policy of every recording (docs/rerun.md)
LAYOUT: Final[Mapping[str, tuple[str, str, float]]] = {
    "alpha": ("alpha/alpha", *_DEG),
    "alpha_w": ("alpha/alpha_w", *_DEG),
    "delta": ("actuator/delta", *_DEG),
    "delta_c": ("actuator/delta_c", *_DEG),
    "delta_m": ("actuator/delta_m", *_DEG),
    "theta": ("attitude/theta", *_DEG),
    "theta_m": ("attitude/theta_m", *_DEG),
    "gamma": ("attitude/gamma", *_DEG),
    "error": ("attitude/error", *_DEG),
    "theta_lr": ("load_relief/theta_lr", *_DEG),
    "dv_n": ("load_relief/dv_n", *_FT_S),
    "omega_fb": ("rate/omega_fb", *_DEG),
    **{f"q{i}": (f"bending/q{i}", *_FT) for i in range(1, N_MODES + 1)},
}
ROOT: Final = "/transient"


def entity(signal: str, root: str = ROOT) -> str:
    """The entity path of history ``signal``."""
    return f"{root}/{LAYOUT[signal][0]}"


def series_in_units(result: TransientResult, signal: str, member: int = 0) -> np.ndarray:
    """History ``signal`` of batch member ``member`` in the recording's unit."""
    return np.asarray(result.history[signal][:, member], dtype=float) * LAYOUT[signal][2]


def log_transient(rec: Any, result: TransientResult, *, delta_limit_rad: float, member: int = 0,
                  root: str = ROOT, beside_bench: bool = False) -> None:
    """Send every recorded history of ``result`` (one ``send_columns`` per signal) and the ±δ limit;
    ``beside_bench``: as the model under a bench's bus recording (lighter, wider, named "(model)")."""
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
        if beside_bench:  # the model's shade, wider, under the bench's line (signals.py)
            style = rr.SeriesLines(names=f"{signal} (model) [{LAYOUT[signal][1]}]", colors=[model_color(signal)],
                                   widths=MODEL_WIDTH)
        else:
            style = rr.SeriesLines(names=f"{signal} [{LAYOUT[signal][1]}]", colors=[COLOR[signal]])
        rec.log(path, style, static=True)
        rr.send_columns(path, indexes=index,
                        columns=rr.Scalars.columns(scalars=series_in_units(result, signal, member)),
                        recording=rec)
    lim = delta_limit_rad * _DEG[1]
    for name, value in (("limit_pos", lim), ("limit_neg", -lim)):
        path = f"{root}/actuator/{name}"
        rec.log(path, rr.SeriesLines(names=f"{'+' if value > 0 else '-'}{lim:g} deg limit", colors=[LIMIT],
                                     widths=1.0), static=True)
        rr.send_columns(path, indexes=[rr.TimeColumn("cycle", sequence=cycles[[0, -1]]),
                                       rr.TimeColumn("sim_time", duration=t[[0, -1]])],
                        columns=rr.Scalars.columns(scalars=np.full(2, value)), recording=rec)
