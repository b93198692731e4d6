"""The five stability margins of the sampled loop (spec §3), from every crossing in each band.

Conventions (the study's): a gain margin is the open-loop gain in dB where the phase crosses −180°
(GML > 0: the conditionally stable loop tolerates that much gain *reduction*; GMH < 0); a phase
margin is the phase distance from −180° where the gain crosses 0 dB, measured as angle(−L) in
degrees (PMR signed: positive when the phase is above −180°; PMB unsigned: the first bending mode is
phase-stabilised, either side counts); GMB is the **maximum** open-loop gain in dB in the band around
the second bending mode.

With several crossings in one band the margin is the worst of them (GML: the smallest gain, GMH: the
largest, PMR/PMB: the smallest phase distance); every crossing is reported. A band with no crossing
gives ``None`` (and its constraint is not met) — PMB too, never an angle: no 0 dB crossing near the
first mode while the band's peak gain (``pmb_peak``: the grid point of the largest gain in the PMB
band, with its phase) is below 0 dB means the mode is *gain-stabilised* there (``pmb_gain_stabilised``;
it has no phase margin). Such a mode meets the PMB constraint (:func:`constraint_met`): spec §3's PMB
is the phase margin of a phase-stabilised mode, which a mode that never reaches 0 dB cannot lose
through its phase; what guards it then is its attenuation, −``pmb_peak_db`` (docs/robustness.md,
"No crossing").

The response is evaluated on a grid that is logarithmic over the whole band plus dense around every
bending-mode frequency, and each crossing found on the grid is refined; the GMB peak too. By default
all of them are refined together in one compiled call (``refine="batch"``, :mod:`acldt_opt.analysis.fast_margins`);
``MarginEngine(..., refine="scalar")`` is the reference: ``brentq`` per crossing and a bounded scalar
search for the peak (the two agree to < 1e-8 dB/deg on the published points, tests/test_kernel.py).
ω = 0 is never evaluated (the θ = γ drift mode puts a pole of the loop at z = 1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from typing import Any

import numpy as np

from flight_sw.backends import DEFAULT_BACKEND, check_backend
from flight_sw.law import LawCoefficients
from flight_sw.params import ParamTable
from plant_sim.linear import Y_DELTA, Y_THETA, Y_V
from plant_sim.schema import build, pair, parse_toml, table, tables
from plant_sim.vehicle import PlantModel

from .cases import CASE_NUMBERS, MARGINS, Case, Constraints
from .fast_margins import LawW, LawZ
from .frequency import SampledPlant, combine, loop_response, sample_plant, unit_circle
from .law_z import combine_z, law_coefficients

_BAND = (0.0, 1.0e4, "rad/s")


@dataclass(frozen=True)
class Bands:
    """Frequency bands in rad/s, one (lo, hi) per margin (``data/bands.toml``: ``[default]`` and
    per-case overrides ``[case.N]``). Each band is positive with lo < hi; that it lies below the
    Nyquist frequency π/T of the loop is the margin engine's business (it knows T)."""

    gml: tuple[float, float] = pair(*_BAND, "low phase crossover (GML)", lo_open=True)
    pmr: tuple[float, float] = pair(*_BAND, "rigid-body 0 dB crossover (PMR)", lo_open=True)
    gmh: tuple[float, float] = pair(*_BAND, "high phase crossover (GMH)", lo_open=True)
    pmb: tuple[float, float] = pair(*_BAND, "first bending pair (PMB)", lo_open=True)
    gmb: tuple[float, float] = pair(*_BAND, "second bending mode peak (GMB)", lo_open=True)

    def of(self, name: str) -> tuple[float, float]:
        """The (lo, hi) band of margin ``name`` (rad/s)."""
        return getattr(self, name)


@dataclass(frozen=True)
class _BandsFile:
    default: Bands = table(Bands, "the bands of every case")
    case: Mapping[str, Mapping[str, Any]] = tables(Bands, [str(n) for n in CASE_NUMBERS],
                                                   "per-case overrides [case.N]", partial=True, optional=True)


def load_bands(case: int, text: str | None = None, source: str = "acldt_opt/data/bands.toml") -> Bands:
    """The bands of ``case``: the packaged defaults (or ``text``) with the case's overrides; a bad
    file raises :class:`plant_sim.schema.DataError` naming the table, the key and the allowed range."""
    if text is None:
        text = resources.files("acldt_opt").joinpath("data/bands.toml").read_text()
    raw = parse_toml(text, source)
    data = build(_BandsFile, raw, source)
    return replace(data.default, **data.case.get(str(case), {}))


@dataclass(frozen=True)
class Crossing:
    """One crossing of the loop: frequency (rad/s), gain (dB) and phase from −180° (deg)."""
    omega: float      # rad/s
    gain_db: float
    phase_deg: float  # angle(−L): distance from −180°, signed


@dataclass
class Margins:
    """The five margins (dB or deg; ``None`` where the band has no crossing), whether the first mode
    is gain-stabilised (PMB ``None``: no 0 dB crossing in its band, the band's peak gain below 0 dB),
    the PMB band's peak gain (dB; the first mode's peak on the grid) and the crossings per margin."""
    gml: float | None
    pmr: float | None
    gmh: float | None
    pmb: float | None
    gmb: float | None
    pmb_gain_stabilised: bool = False
    crossings: dict[str, list[Crossing]] = field(default_factory=dict)
    pmb_peak: Crossing | None = None  # the largest gain in the PMB band (grid point), its phase from −180°

    @property
    def pmb_peak_db(self) -> float | None:
        """The PMB band's peak gain (dB): below 0 dB the first mode is gain-stabilised."""
        return None if self.pmb_peak is None else self.pmb_peak.gain_db

    def as_dict(self) -> dict[str, float | None]:
        """The five margins by name (``gml`` ... ``gmb``)."""
        return {m: getattr(self, m) for m in MARGINS}


def constraint_met(name: str, value: float | None, constraints: Constraints, *,
                   gain_stabilised: bool = False) -> bool | None:
    """The spec's rule: GML/PMR/PMB value + range ≥ constraint; GMH/GMB |value| + range ≥
    |constraint| — and GMH/GMB must be negative (a positive high-frequency gain margin is an
    unstable loop, not a large margin). A missing margin is not met, except PMB of a gain-stabilised
    first mode (``gain_stabilised``, value ``None``): the PMB constraint is met, see the module doc.
    ``None`` where the case has no such constraint."""
    if name not in constraints.values:
        return None
    if name == "pmb" and value is None and gain_stabilised:
        return True
    if value is None or not math.isfinite(value):
        return False
    c, r = constraints.values[name], constraints.ranges[name]
    if name in ("gmh", "gmb"):
        return value < 0.0 and abs(value) + r >= abs(c) - 1e-12
    return value + r >= c - 1e-12


def constraints_met(margins: Margins, constraints: Constraints) -> dict[str, bool]:
    """Per constrained margin of the case, whether ``margins`` meets it (:func:`constraint_met`)."""
    out = {}
    for m in MARGINS:
        met = constraint_met(m, getattr(margins, m), constraints, gain_stabilised=margins.pmb_gain_stabilised)
        if met is not None:
            out[m] = met
    return out


def frequency_grid(pm: PlantModel, lo: float, hi: float, n_log: int = 1500, n_mode: int = 240,
                   spread: float = 0.08) -> np.ndarray:
    """Log grid over [lo, hi] plus a dense linear grid within ±spread around each mode."""
    parts = [np.logspace(math.log10(lo), math.log10(hi), n_log)]
    for w in pm.w:
        a, b = max(lo, w * (1 - spread)), min(hi, w * (1 + spread))
        if a < b:
            parts.append(np.linspace(a, b, n_mode))
    return np.unique(np.concatenate(parts))


class MarginEngine:
    """Margins of flight-software tables on one sampled plant (the plant is discretised once)."""

    def __init__(self, pm: PlantModel, bands: Bands, sp: SampledPlant | None = None, refine: str = "batch",
                 *, backend: str = DEFAULT_BACKEND, word_bits: int | None = None, z_domain: bool | None = None):
        if refine not in ("batch", "scalar"):
            raise ValueError(f"refine must be 'batch' or 'scalar', got {refine!r}")
        self.refine = refine  # "batch": acldt_opt.analysis.fast_margins; "scalar": brentq per crossing (reference)
        # the law analysed: float64 from the table's w-plane forms (frequency.combine); any other
        # backend (or a word length) from the z-domain biquads it runs (law_z.combine_z);
        # z_domain=True takes the z-domain path for float64 too (the cross-check of the two)
        self.backend = check_backend(backend)
        self.word_bits = word_bits
        needs_z = backend != DEFAULT_BACKEND or word_bits is not None
        if z_domain is False and needs_z:
            raise ValueError(f"backend {backend!r} (word length {word_bits}) is analysed in the z-domain only")
        self.z_domain = needs_z if z_domain is None else z_domain
        self.pm = pm
        self.bands = bands
        self.sp = sp or sample_plant(pm)
        self.T = self.sp.T
        nyq = math.pi / self.T
        lo = min(b[0] for b in (bands.gml, bands.pmr, bands.gmh, bands.pmb, bands.gmb))
        hi = min(max(b[1] for b in (bands.gml, bands.pmr, bands.gmh, bands.pmb, bands.gmb)), nyq * 0.9999)
        self.omega = frequency_grid(pm, lo, hi)
        self._z = unit_circle(self.omega, self.T)
        self._h = self.sp.responses(self._z)[:3]  # the plant does not depend on the table: once
        zi = 1.0 / self._z  # the grid's w-plane points and plant rows, contiguous, for the batched refinement
        self._fast_grid = ((1.0 - zi) / (1.0 + zi),
                           np.ascontiguousarray(np.stack([self._h[Y_THETA], self._h[Y_V], self._h[Y_DELTA]])))

    def coefficients(self, table: ParamTable) -> LawCoefficients:
        """The difference-equation coefficients the engine's backend runs for ``table`` (as floats)."""
        return law_coefficients(table, self.T, self.backend, self.word_bits)

    def loop(self, table: ParamTable, omega: np.ndarray | None = None) -> np.ndarray:
        """L on ``omega`` (default: the engine's grid, with the cached plant responses)."""
        if self.z_domain:
            c = self.coefficients(table)
            if omega is None:
                return combine_z(self._h, c, self._z).loop
            z = unit_circle(omega, self.T)
            return combine_z(self.sp.responses(z)[:3], c, z).loop
        if omega is None:
            return combine(self._h, table, self.T, self._z).loop
        return loop_response(self.sp, table, unit_circle(omega, self.T)).loop

    def compiled_law(self, table: ParamTable) -> LawW | LawZ:
        """The compiled evaluator of ``table``'s loop for the batched refinement."""
        return LawZ(self.sp, self.coefficients(table)) if self.z_domain else LawW(self.sp, table)

    def _l1(self, table: ParamTable, w: float) -> complex:
        return complex(self.loop(table, np.array([w]))[0])

    def margins(self, table: ParamTable) -> Margins:
        """The five margins of ``table``, refined batched or scalar as the engine is set."""
        if self.refine == "batch":
            return self.margins_batched(table)
        return self.margins_scalar(table)

    def margins_batched(self, table: ParamTable) -> Margins:
        """The margins with every crossing and the GMB peak refined together in one compiled call
        (:mod:`acldt_opt.analysis.fast_margins`); the same :class:`Margins` as :meth:`margins_scalar`."""
        om = self.omega
        law_w = self.compiled_law(table)
        L = law_w.loop_on(*self._fast_grid)
        gain = 20.0 * np.log10(np.abs(L))
        ph = np.degrees(np.angle(-L))
        found = band_crossings(om, gain, ph, self.bands)
        names = [f[0] for f in found]
        idx = np.array([f[1] for f in found], dtype=int)
        is_phase = np.array([f[2] for f in found], dtype=bool)
        pair = np.stack([idx, idx + 1], axis=1)
        val = np.where(is_phase[:, None], ph[pair], np.log10(np.abs(L[pair])))
        exact = val[:, 0] == 0.0
        top = gmb_peak(om, gain, self.bands)
        i_pk, peak = top if top is not None else (None, None)

        ref = ~exact
        roots = om[idx].astype(float)
        wpk = None
        if ref.any() or peak is not None:
            r, wpk = law_w.refine(om[idx][ref], om[idx + 1][ref], is_phase[ref], val[ref, 0], val[ref, 1], peak)
            roots[ref] = r
        # the values at the refined frequencies: one evaluation
        pts = np.concatenate([roots, [wpk] if wpk is not None else []])
        Lr = law_w.loop(pts) if len(pts) else np.zeros(0, dtype=complex)
        cr: dict[str, list[Crossing]] = {n: [] for n in ("gml", "pmr", "gmh", "pmb")}
        for n, w0, l0 in zip(names, roots, Lr[:len(roots)]):
            cr[n].append(Crossing(float(w0), 20 * math.log10(abs(l0)), math.degrees(np.angle(-l0))))
        top_crossing = None
        if peak is not None:
            lpk = complex(Lr[-1])
            wp = wpk
            if not abs(lpk) >= abs(L[i_pk]):
                wp, lpk = float(om[i_pk]), complex(L[i_pk])
            top_crossing = Crossing(wp, 20 * math.log10(abs(lpk)), math.degrees(np.angle(-lpk)))
        return summarise(cr, top_crossing, band_peak(om, gain, ph, self.bands.pmb))

    def margins_scalar(self, table: ParamTable) -> Margins:
        """The reference refinement: brentq per crossing, bounded minimize_scalar for the GMB peak."""
        # here, not at the top: scipy.optimize is 4.5 s of imports in the one-CPU guest (0.3 s on the host),
        # and the bench's processes (acldt sil, the bench worker) use the batch refinement only
        from scipy.optimize import brentq, minimize_scalar

        om = self.omega
        L = self.loop(table)
        gain = 20.0 * np.log10(np.abs(L))
        ph = np.degrees(np.angle(-L))  # distance from −180°, in (−180, 180]
        cr: dict[str, list[Crossing]] = {n: [] for n in ("gml", "pmr", "gmh", "pmb")}
        for name, i, phase in band_crossings(om, gain, ph, self.bands):
            if phase:
                f = lambda w: math.degrees(np.angle(-self._l1(table, w)))  # noqa: E731
                w0 = brentq(f, om[i], om[i + 1], xtol=1e-9, rtol=1e-11) if ph[i] != 0 else om[i]
            else:
                f = lambda w: math.log10(abs(self._l1(table, w)))  # noqa: E731
                w0 = brentq(f, om[i], om[i + 1], xtol=1e-9, rtol=1e-11) if gain[i] != 0 else om[i]
            l0 = self._l1(table, w0)
            cr[name].append(Crossing(w0, 20 * math.log10(abs(l0)), math.degrees(np.angle(-l0))))
        top = gmb_peak(om, gain, self.bands)
        top_crossing = None
        if top is not None:
            i, (a, b) = top
            res = minimize_scalar(lambda w: -abs(self._l1(table, w)), bounds=(a, b), method="bounded",
                                  options={"xatol": 1e-7})
            wpk = float(res.x) if -res.fun >= abs(L[i]) else float(om[i])
            lpk = self._l1(table, wpk)
            top_crossing = Crossing(wpk, 20 * math.log10(abs(lpk)), math.degrees(np.angle(-lpk)))
        return summarise(cr, top_crossing, band_peak(om, gain, ph, self.bands.pmb))


def band_crossings(om: np.ndarray, gain_db: np.ndarray, phase_deg: np.ndarray,
                   bands: Bands) -> list[tuple[str, int, bool]]:
    """Every interval (om[i], om[i+1]) of an ascending frequency grid that holds a margin's crossing,
    both ends in the margin's band: (margin, i, is_phase), band by band (GML, PMR, GMH, PMB), in
    frequency order. A phase crossing is a sign change of angle(−L) with |angle| < 90° at both ends
    (−180°, not the ±180° wrap); a gain crossing is a sign change of the gain in dB. The analytic
    engine refines each on the loop itself; :mod:`acldt_opt.measure.estimate` interpolates measured points."""
    out = []
    for name, phase in (("gml", True), ("pmr", False), ("gmh", True), ("pmb", False)):
        lo, hi = bands.of(name)
        mask = (om >= lo) & (om <= hi)
        if phase:
            idx = np.nonzero(mask[:-1] & mask[1:] & (np.sign(phase_deg[:-1]) != np.sign(phase_deg[1:]))
                             & (np.abs(phase_deg[:-1]) < 90.0) & (np.abs(phase_deg[1:]) < 90.0))[0]
        else:
            idx = np.nonzero(mask[:-1] & mask[1:] & (np.sign(gain_db[:-1]) != np.sign(gain_db[1:])))[0]
        out += [(name, int(i), phase) for i in idx]
    return out


def gmb_peak(om: np.ndarray, gain_db: np.ndarray, bands: Bands) -> tuple[int, tuple[float, float]] | None:
    """The grid point of the largest gain in the GMB band and the interval around it (its neighbours,
    clipped to the band) where the peak is refined; None if the band holds no grid point."""
    gmask = (om >= bands.gmb[0]) & (om <= bands.gmb[1])
    if not np.any(gmask):
        return None
    i = int(np.flatnonzero(gmask)[np.argmax(gain_db[gmask])])
    a, b = om[max(i - 1, 0)], om[min(i + 1, len(om) - 1)]
    lo, hi = bands.gmb
    return i, (max(a, lo), min(b, hi))


def summarise(cr: dict[str, list[Crossing]], gmb: Crossing | None, pmb_peak: Crossing | None = None) -> Margins:
    """The margins of the crossings found in each band (the study's rule: the worst one counts —
    GML the smallest gain, GMH the largest, PMR the smallest phase distance, PMB the smallest
    unsigned one; ``None`` where a band has none) and of the GMB peak ``gmb``. ``pmb_peak`` is the
    PMB band's peak: with no crossing there the first mode is gain-stabilised when its gain is below
    0 dB (or not known)."""
    gml = min((c.gain_db for c in cr["gml"]), default=None)
    gmh = max((c.gain_db for c in cr["gmh"]), default=None)
    pmr = min((c.phase_deg for c in cr["pmr"]), default=None)
    pmb = min((abs(c.phase_deg) for c in cr["pmb"]), default=None)
    pmb_gs = pmb is None and (pmb_peak is None or pmb_peak.gain_db < 0.0)
    if gmb is not None:
        cr["gmb"] = [gmb]
    return Margins(gml=gml, pmr=pmr, gmh=gmh, pmb=pmb, gmb=None if gmb is None else gmb.gain_db,
                   pmb_gain_stabilised=pmb_gs, crossings=cr, pmb_peak=pmb_peak)


def band_peak(om: np.ndarray, gain_db: np.ndarray, phase_deg: np.ndarray, band: tuple[float, float]) -> Crossing | None:
    """The grid point of the largest gain within ``band`` (``None`` if the band holds none)."""
    idx = np.flatnonzero((om >= band[0]) & (om <= band[1]))
    if idx.size == 0:
        return None
    i = int(idx[np.argmax(gain_db[idx])])
    return Crossing(float(om[i]), float(gain_db[i]), float(phase_deg[i]))


def case_margins(case: Case, pm: PlantModel, table: ParamTable,
                 engine: MarginEngine | None = None) -> tuple[Margins, dict[str, bool]]:
    """Margins and the constraints met for a table on a case's plant."""
    engine = engine or MarginEngine(pm, load_bands(case.number))
    m = engine.margins(table)
    return m, constraints_met(m, case.constraints)
