"""The blueprints shipped with the recordings: the views a control engineer opens first.

* :func:`evaluation_blueprint` — the transient grouped by loop (α vs α_w; δ and δc with the ±limits;
  θ and θ_m; load relief θ_LR and ΔV_N; the rate feedback ω_FB; the bending coordinates) beside the
  frequency response (Bode gain and phase on ``log10_omega``, Nichols, the margin table);
* :func:`optimizer_blueprint` — Max α, each margin against its constraint line and the parameter
  vector on ``iteration``, each major loop's Bode and the current Nichols curve;
* :func:`bus_blueprint` — the SIL bus recording: the same loops from the DBC signals
  (``/bus/<FRAME>/<SIGNAL>``), each drawn over the in-process run of the same design where the
  recording holds it (``/transient/...``, :mod:`.model`: :func:`overlay_views`), flight-software
  timing and the event log.

Every loop view is in the recordings' display units (angles in degrees: docs/rerun.md, the unit
policy), so a bench's signal and the model's share one axis.
"""

from __future__ import annotations

from typing import Any

from ..analysis.margins import MARGINS
from .signals import bus_entity
from .transient import entity


def _rrb() -> Any:
    import rerun.blueprint as rrb

    return rrb


def _series(name: str, contents: list[str], timeline: str | None = None) -> Any:
    """A time-series view; ``timeline`` names the one its x axis is meant for (a view follows the
    time panel's timeline: select ``log10_omega`` there for the Bode views)."""
    if timeline and timeline not in name:
        name = f"{name} [{timeline}]"
    return _rrb().TimeSeriesView(name=name, origin="/", contents=contents)


def _nichols(name: str, origin: str) -> Any:
    rrb = _rrb()
    return rrb.Spatial3DView(name=name, origin=origin, line_grid=rrb.LineGrid3D(visible=False),
                             eye_controls=rrb.EyeControls3D(position=(-180.0, 0.0, 700.0),
                                                            look_target=(-180.0, 0.0, 0.0), eye_up=(0.0, 1.0, 0.0)))


def transient_views(root: str = "/transient") -> list[Any]:
    return [
        _series("alpha and wind alpha_w [deg]", [f"{root}/alpha/**"]),
        _series("nozzle delta, command delta_c, measured delta_m, limits [deg]", [f"{root}/actuator/**"]),
        _series("attitude theta, theta_m, gamma, error [deg]", [f"{root}/attitude/**"]),
        _series("load relief theta_LR [deg]", [f"{root}/load_relief/theta_lr"]),
        _series("rate feedback omega_FB [deg]", [f"{root}/rate/**"]),
        _series("bending q1..q7 [ft]", [f"{root}/bending/**"]),
    ]


def frequency_views(root: str = "/frequency") -> list[Any]:
    rrb = _rrb()
    return [
        rrb.Vertical(
            _series("Bode gain |L| dB", [f"{root}/bode/gain/**"], "log10_omega"),
            _series("Bode phase deg", [f"{root}/bode/phase/**"], "log10_omega"),
            name="Bode"),
        rrb.Vertical(_nichols("Nichols (x: phase deg, y: gain dB)", f"{root}/nichols"),
                     rrb.TextDocumentView(name="margins", origin=f"{root}/margins"), row_shares=[3, 1]),
    ]


def evaluation_blueprint() -> Any:
    rrb = _rrb()
    return rrb.Blueprint(
        rrb.Tabs(rrb.Grid(*transient_views(), name="transient"),
                 rrb.Horizontal(*frequency_views(), name="frequency response")),
        rrb.TimePanel(timeline="sim_time"), collapse_panels=False)


def optimizer_blueprint(root: str = "/optimize") -> Any:
    rrb = _rrb()
    margins = [_series(f"{m.upper()} vs constraint", [f"{root}/margins/{m}/**"], "iteration") for m in MARGINS]
    return rrb.Blueprint(
        rrb.Tabs(
            rrb.Grid(_series("Max alpha [deg]", [f"{root}/max_alpha"], "iteration"), *margins,
                     name="margins per iteration"),
            rrb.Grid(_series("parameters (relative to the start)", [f"{root}/params/**"], "iteration"),
                     name="parameters"),
            rrb.Horizontal(
                rrb.Vertical(_series("Bode gain per major loop", [f"{root}/frequency/**/gain"], "log10_omega"),
                             _series("Bode phase per major loop", [f"{root}/frequency/**/phase"], "log10_omega")),
                _nichols("Nichols at the current iteration", f"{root}/nichols"),
                name="frequency response"),
        ),
        rrb.TimePanel(timeline="iteration"))


#: the loop views: (title, unit, the loop signals it shows, more entities of the bench's recording)
LOOPS: tuple[tuple[str, str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("alpha and wind alpha_w", "deg", ("alpha", "alpha_w"), ()),
    ("nozzle delta, command delta_c, measured delta_m, limits", "deg", ("delta", "delta_c", "delta_m"),
     ("/limits/**",)),
    ("attitude theta, theta_m, gamma, error", "deg", ("theta", "theta_m", "gamma", "error"), ()),
    ("load relief theta_LR", "deg", ("theta_lr",), ()),
    ("rate feedback omega_FB", "deg", ("omega_fb",), ()),
    ("bending q1..q7", "ft", tuple(f"q{i}" for i in range(1, 8)), ()),
)


def overlay_views() -> list[Any]:
    """Each loop view with the bench's bus signals (``/bus/...``) over the model's (``/transient/...``)."""
    return [_series(f"{title} [{unit}]: bench over model", [e for s in signals for e in (entity(s), bus_entity(s))]
                    + list(more)) for title, unit, signals, more in LOOPS]


def bus_blueprint() -> Any:
    rrb = _rrb()
    b = "/bus"
    timing = [_series("flight software timing [us]", [f"{b}/FSW_TLM_1/EXEC_TIME", f"{b}/FSW_TLM_6/LATENCY",
                                                      f"{b}/FSW_TLM_4/JITTER", f"{b}/FSW_TLM_6/MAX_EXEC_TIME"]),
              _series("overruns", [f"{b}/FSW_TLM_4/OVERRUNS", f"{b}/STATUS_PLANT/OVERRUNS"]),
              rrb.TextLogView(name="events", origin="/events")]
    return rrb.Blueprint(rrb.Tabs(rrb.Grid(*overlay_views(), name="loops: bench over model"),
                                  rrb.Grid(*timing, name="timing and events"),
                                  rrb.TimeSeriesView(name="every signal", origin="/bus")),
                         rrb.TimePanel(timeline="sim_time"), collapse_panels=False)
