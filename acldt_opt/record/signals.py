"""The loop's signals in every recording: where the bench's bus and the in-process model log each one,
and its colour.

One table, so that a SIL recording (``/bus/<FRAME>/<SIGNAL>``) and the in-process run of the same
design (``/transient/...``, :mod:`.transient`) show the same quantity in the same unit (the unit
policy: angles in degrees, ``bus_defs.recorder.display_unit``) and overlay in one view
(:func:`acldt_opt.record.blueprint.overlay_views`). Each signal has its own colour within its view (α
and α_w, or θ, θ_m, γ and the error, never share one): the bench's line in the colour itself, the
model's the same hue, translucent and wider, so that the bench's line shows through it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final

from plant_sim.eom import N_MODES

RGB = tuple[int, int, int]

#: loop signal (the transient history's name) → (DBC frame, signal) the bench carries it in
BUS: Final[Mapping[str, tuple[str, str]]] = {
    "alpha": ("TRUTH_2", "ALPHA"), "alpha_w": ("TRUTH_2", "ALPHA_W"),
    "delta": ("TRUTH_4", "DELTA"), "delta_c": ("ACT_CMD", "DELTA_C"), "delta_m": ("SENSORS_NOZ", "DELTA_M"),
    "theta": ("TRUTH_3", "THETA"), "theta_m": ("SENSORS_IMU", "THETA_M"), "gamma": ("TRUTH_4", "GAMMA"),
    "error": ("FSW_TLM_2", "ATT_ERR"),
    "theta_lr": ("FSW_TLM_2", "THETA_LR"), "dv_n": ("SENSORS_IMU", "DV_N"),
    "omega_fb": ("FSW_TLM_3", "OMEGA_FB"),
    **{f"q{i}": (f"TRUTH_{6 + (i - 1) // 2}", f"Q{i}") for i in range(1, N_MODES + 1)},
}

_BLUE, _ORANGE, _GREEN, _PURPLE = (31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189)
_BROWN, _PINK, _OLIVE, _CYAN, _GREY = (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207), (90, 90, 90)
#: the red of the ±δ limit lines (no signal uses it)
LIMIT: Final[RGB] = (214, 39, 40)

#: loop signal → its colour (distinct within each view of :func:`acldt_opt.record.blueprint.transient_views`)
COLOR: Final[Mapping[str, RGB]] = {
    "alpha": _BLUE, "alpha_w": _ORANGE,
    "delta": _GREEN, "delta_c": _PURPLE, "delta_m": _BROWN,
    "theta": _BLUE, "theta_m": _CYAN, "gamma": _OLIVE, "error": _PINK,
    "theta_lr": _PURPLE, "dv_n": _GREY,
    "omega_fb": _GREEN,
    **dict(zip((f"q{i}" for i in range(1, N_MODES + 1)), (_BLUE, _ORANGE, _GREEN, _PURPLE, _BROWN, _PINK, _CYAN))),
}

#: line widths (UI points) of the model and of the bench where both are drawn
MODEL_WIDTH: Final = 5.0
BENCH_WIDTH: Final = 1.5
#: the model's opacity: a wide translucent band, the bench's thin line visible through it wherever the
#: viewer draws it (a lockstep bench equals the model to the wire's LSB: the lines coincide)
MODEL_ALPHA: Final = 100


def model_color(signal: str) -> tuple[int, int, int, int]:
    """The model's shade of ``signal``'s colour: the same hue, translucent (RGBA)."""
    return (*COLOR[signal], MODEL_ALPHA)


def bus_entity(signal: str) -> str:
    """The bench's entity of loop ``signal``: ``/bus/<FRAME>/<SIGNAL>``."""
    frame, sig = BUS[signal]
    return f"/bus/{frame}/{sig}"


def bus_colors() -> dict[str, RGB]:
    """The bench's colour of each loop signal's bus entity (``RerunRecorder(colors=...)``)."""
    return {bus_entity(s): COLOR[s] for s in BUS}


def bus_widths() -> dict[str, float]:
    """The bench's line width of each loop signal's bus entity (``RerunRecorder(widths=...)``)."""
    return {bus_entity(s): BENCH_WIDTH for s in BUS}
