"""Where and how hard to inject: the test signal of a loop measurement, planned from the analytic loop.

An HIL engineer places the dwells where the model says the loop crosses 0 dB or −180° and measures
there. :func:`plan_dwell` does the same (docs/measure.md): it asks the margin engine for every
crossing in every band and puts a tone on each and one either side (``bracket_bins`` frequency bins
of the window away, inside the band), and five tones one bin apart over the second bending peak (GMB),
where the measured response is fitted with a resonance (:mod:`.estimate`). All tones run at once
(a multisine with Schroeder phases): the run settles once, and one window resolves tones at least a
bin (2π/window) apart. The measured margins are found from these points alone; the analytic model
only chose where to look.

Amplitudes: the same amplitude s at the plant's input for every tone, the largest for which the
worst case (every tone at its peak together) keeps ``fraction`` of each limiter's headroom — the
bucket limit and the actuator's stop and rate limit for the command and nozzle, the magnitude limit
for the attitude error x — and the injected sum within the flight software's own rule
(:data:`flight_sw.injection.HEADROOM` of the bucket limit). Each tone's injected amplitude is then
s·|1 + L(jω)|. Every value is as the wire carries it, every frequency the one the phase increment runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bus_defs import dbc
from flight_sw.injection import HEADROOM, MAX_TONES, InjectionConfig, Tone, injected_omega
from flight_sw.params import ParamTable

from ..analysis.cycle_map import closed_loop_eigenvalues
from ..analysis.frequency import law_terms, unit_circle
from ..analysis.margins import Crossing, MarginEngine

__all__ = ["MeasurePlan", "PlannedTone", "plan_chirp", "plan_dwell", "settling_time", "wire_tone"]

#: the largest planned amplitude at the plant's input (rad): small-signal, far from every limiter
MAX_PLANT_AMPLITUDE = 2e-3
#: the injected sum stays this far inside the flight software's headroom rule (wire rounding)
_RULE_MARGIN = 0.9


@dataclass(frozen=True)
class PlannedTone:
    """One tone: the injected frequency (rad/s, the phase increment's), amplitude and starting phase
    as the wire carries them, what it measures (``gml``, ``gml-``, ``gml+``, ``gmb+1`` …) and the
    MEAS_TONE.FREQ value sent."""

    omega: float
    amplitude: float
    phase: float
    role: str
    wire_omega: float


@dataclass(frozen=True)
class MeasurePlan:
    """The test signal of one measurement run and how its record is to be cut."""

    signal: str  # "DWELL" or "CHIRP"
    tones: tuple[PlannedTone, ...]
    ramp_cycles: int
    run_cycles: int
    settle_cycles: int  # the estimate uses cycles settle_cycles … run_cycles − 1
    T: float
    plant_amplitude: float  # planned amplitude at the plant's input per tone (rad)
    binding: str  # the limit that set it
    analytic: dict[str, list[Crossing]] = field(default_factory=dict)  # where the model put the crossings

    def injection(self) -> InjectionConfig:
        """What the flight software is asked to arm."""
        return InjectionConfig(self.signal, tuple(Tone(t.wire_omega, t.amplitude, t.phase) for t in self.tones),
                               self.ramp_cycles, self.run_cycles)

    def to_json(self) -> dict:
        """The plan as a JSON-ready dict: signal, cycles, amplitude at the plant (rad), the binding limit
        and every tone."""
        return {"signal": self.signal, "run_cycles": self.run_cycles, "settle_cycles": self.settle_cycles,
                "ramp_cycles": self.ramp_cycles, "plant_amplitude_rad": self.plant_amplitude,
                "binding_limit": self.binding,
                "tones": [{"rad_s": t.omega, "amplitude_rad": t.amplitude, "phase_rad": t.phase, "role": t.role}
                          for t in self.tones]}


def wire_tone(omega: float, amplitude: float, phase: float, role: str, T: float) -> PlannedTone:
    """A tone as MEAS_TONE carries it (amplitude rounded down, never over the rule) and the frequency
    the flight software will actually run."""
    w = float(dbc.wire_value("MEAS_TONE", "FREQ", omega))
    lsb = dbc.signal_lsb("MEAS_TONE", "AMPLITUDE")
    a = min(math.floor(amplitude / lsb) * lsb, float(dbc.signal("MEAS_TONE", "AMPLITUDE").maximum))
    ph = float(dbc.wire_value("MEAS_TONE", "PHASE", phase % (2 * math.pi)))
    return PlannedTone(omega=injected_omega(w, T), amplitude=a, phase=ph, role=role, wire_omega=w)


def _placements(engine: MarginEngine, crossings: dict[str, list[Crossing]], bin_w: float,
                bracket_bins: float, gmb_points: int) -> list[tuple[float, str]]:
    """(ω, role) of every tone, centres first: a crossing's, then its brackets, then the GMB points;
    a tone closer than 0.75 bin to one already placed is dropped."""
    centres, others = [], []
    for name in ("gml", "pmr", "gmh", "pmb"):
        lo, hi = engine.bands.of(name)
        for c in crossings.get(name, []):
            centres.append((c.omega, name))
            for sign, tag in ((-1, "-"), (1, "+")):
                others.append((min(max(c.omega + sign * bracket_bins * bin_w, lo), hi), name + tag))
    if crossings.get("gmb"):
        lo, hi = engine.bands.gmb
        peak = crossings["gmb"][0].omega
        half = gmb_points // 2
        for j in range(-half, gmb_points - half):
            others.append((min(max(peak + j * bin_w, lo), hi), "gmb" if j == 0 else f"gmb{j:+d}"))
    placed: list[tuple[float, str]] = []
    for w, role in centres + others:
        if all(abs(w - p) >= 0.75 * bin_w for p, _ in placed):
            placed.append((w, role))
    return sorted(placed)


def _per_unit(engine: MarginEngine, table: ParamTable, omega: np.ndarray) -> dict[str, np.ndarray]:
    """Complex responses per unit amplitude at the plant's input: the command u itself, the nozzle δ,
    its rate δ̇, the attitude error x = −(θ_m + θ_LR) the magnitude limiter sees, and the injection
    1 + L that produces it."""
    z = unit_circle(omega, engine.T)
    h = engine.sp.responses(z)
    t = law_terms(table, engine.T, z)
    dv = t["diff"] * h[1]
    x = -(h[0] + t["lp_lr"] * (table.kv_lr * dv + table.kd_lr * h[2]))
    return {"command": np.ones_like(h[2]), "delta": h[2], "rate": 1j * omega * h[2], "x": x,
            "inject": 1.0 + engine.loop(table, omega)}


def _peak(responses: np.ndarray, omega: np.ndarray, phases: np.ndarray, window_s: float) -> float:
    """The largest |Σᵢ Re(Qᵢ e^{j(ωᵢt + φᵢ)})| over the window: the steady-state peak of a quantity
    whose per-unit responses to the tones are ``responses`` (the tones' phases ``phases``)."""
    t = np.arange(0.0, window_s, 1e-3)
    q = np.real((responses * np.exp(1j * phases))[None, :] * np.exp(1j * np.outer(t, omega))).sum(axis=1)
    return float(np.max(np.abs(q)))


def _amplitude(engine: MarginEngine, table: ParamTable, omega: np.ndarray, phases: np.ndarray, fraction: float,
               window_s: float) -> tuple[float, str]:
    """The common plant-input amplitude of the tones and the limit that binds it: ``fraction`` of
    each limiter's range for the steady-state peak of the multisine (computed, not the sum of the
    amplitudes), and the flight software's worst-case rule for the injected amplitudes."""
    pm = engine.pm
    u = _per_unit(engine, table, omega)
    ph_u = phases - np.angle(u["inject"])  # the plant-input phases of injected phases ``phases``

    def peak(name: str) -> float:
        return _peak(u[name], omega, ph_u, window_s)

    limits = {
        "bucket limit": fraction * table.bucket_limit / peak("command"),
        "actuator stop": fraction * pm.act_lim / peak("delta"),
        "actuator rate": fraction * pm.act_rate / peak("rate"),
        "magnitude limit": fraction * table.mag_limit / peak("x"),
        "injection headroom": _RULE_MARGIN * HEADROOM * table.bucket_limit / float(np.sum(np.abs(u["inject"]))),
        "small signal": MAX_PLANT_AMPLITUDE,
    }
    binding = min(limits, key=limits.__getitem__)
    return limits[binding], binding


def settling_time(engine: MarginEngine, table: ParamTable, omega: np.ndarray, *, time_constants: float = 3.5,
                  lo: float = 7.0, hi: float = 20.0) -> float:
    """How long (s) the dwell at ``omega`` settles before its window: ``time_constants`` time constants
    of the slowest closed-loop mode of the simulated loop (:func:`acldt_opt.analysis.cycle_map.closed_loop_eigenvalues`,
    RK4 plant) within 3 rad/s of a tone, in [lo, hi] s. A lightly damped bending mode under a tone
    rings for seconds; its transient in the window biases the tones next to it."""
    T = engine.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.log(closed_loop_eigenvalues(engine.pm, table, plant="rk4").astype(complex)) / T
    near = [x for x in s if abs(x.imag) > 1.0 and np.min(np.abs(abs(x.imag) - omega)) < 3.0 and x.real < 0]
    if not near:
        return lo
    sigma = min(-x.real for x in near)
    return float(min(max(time_constants / sigma, lo), hi))


def plan_dwell(engine: MarginEngine, table: ParamTable, *, settle_s: float | None = None, window_s: float = 8.0,
               ramp_s: float = 1.0, fraction: float = 0.5, bracket_bins: float = 2.0,
               gmb_points: int = 5) -> MeasurePlan:
    """The multisine dwell of ``table``'s loop on ``engine``'s plant (see the module doc);
    ``settle_s`` None: :func:`settling_time`."""
    T = engine.T
    crossings = engine.margins(table).crossings
    bin_w = 2.0 * math.pi / window_s
    placed = _placements(engine, crossings, bin_w, bracket_bins, gmb_points)
    if not placed:
        raise ValueError("the analytic loop has no crossing in any band: nothing to place a dwell on")
    if len(placed) > MAX_TONES:
        raise ValueError(f"{len(placed)} tones planned, the injection takes {MAX_TONES}: use fewer GMB points")
    omega = np.array([w for w, _ in placed])
    n = len(placed)
    phases = np.array([-math.pi * i * (i - 1) / n for i in range(n)])  # Schroeder's: a low crest factor
    s, binding = _amplitude(engine, table, omega, phases, fraction, window_s)
    inject = np.abs(_per_unit(engine, table, omega)["inject"])
    tones = tuple(wire_tone(w, s * inject[i], phases[i], role, T) for i, (w, role) in enumerate(placed))
    settle = int(round((settle_s if settle_s is not None else settling_time(engine, table, omega)) / T))
    return MeasurePlan(signal="DWELL", tones=tones, ramp_cycles=min(int(round(ramp_s / T)), 255, settle),
                       run_cycles=settle + int(round(window_s / T)), settle_cycles=settle, T=T,
                       plant_amplitude=s, binding=binding, analytic=crossings)


def plan_chirp(engine: MarginEngine, table: ParamTable, *, lo: float = 1.0, hi: float = 150.0,
               run_s: float = 60.0, settle_s: float = 2.0, fraction: float = 0.5) -> MeasurePlan:
    """A logarithmic sweep from ``lo`` to ``hi`` rad/s over the run, one amplitude, sized so that the
    plant's input keeps ``fraction`` of every limiter's headroom wherever the sweep is."""
    T = engine.T
    grid = np.linspace(lo, hi, 400)
    u = {k: np.abs(v) for k, v in _per_unit(engine, table, grid).items()}
    per_e = 1.0 / u["inject"]  # plant-input amplitude per unit injected
    pm = engine.pm
    limits = {"bucket limit": fraction * table.bucket_limit / float(np.max(per_e)),
              "actuator stop": fraction * pm.act_lim / float(np.max(per_e * u["delta"])),
              "actuator rate": fraction * pm.act_rate / float(np.max(per_e * u["rate"])),
              "magnitude limit": fraction * table.mag_limit / float(np.max(per_e * u["x"])),
              "injection headroom": _RULE_MARGIN * HEADROOM * table.bucket_limit,
              "small signal": MAX_PLANT_AMPLITUDE / float(np.max(per_e))}
    binding = min(limits, key=limits.__getitem__)
    a = limits[binding]
    tones = (wire_tone(lo, a, 0.0, "chirp start", T), wire_tone(hi, 0.0, 0.0, "chirp end", T))
    settle = int(round(settle_s / T))
    return MeasurePlan(signal="CHIRP", tones=tones, ramp_cycles=min(settle, 255), run_cycles=int(round(run_s / T)),
                       settle_cycles=settle, T=T, plant_amplitude=float(a * np.max(per_e)), binding=binding,
                       analytic=engine.margins(table).crossings)
