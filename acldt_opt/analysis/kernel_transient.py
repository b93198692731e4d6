"""Compiled closed-loop transient: :func:`acldt_opt.transient.simulate` as one numba loop.

``simulate_compiled(pm, tables, cfg, record=False)`` has the signature and the result of
:func:`acldt_opt.transient.simulate` (which stays the readable numpy reference) and reproduces it to
rounding: the plant cycle of :mod:`plant_sim.kernel` and the law step of :mod:`flight_sw.kernel` —
the float64 law (``law_step``) or, for ``cfg.backend == "fixed"``, the fixed-point law
(``fixed_law_step``, bit for bit :func:`flight_sw.law_fixed.step`, at ``cfg.word_bits``),
the IMU noise drawn by numpy with the same seeded stream (:func:`plant_sim.kernel.noise_table`) and
passed in, and ``cfg.wire`` (binary32 parameter table, DBC wire rounding of θ_m, ΔV_N, δ_m and δc:
clamp to the DBC range, nearest LSB, ties to even — the LSBs and ranges are read from the DBC once).

Batch members are independent (they share only the noise). A single table (or ``record=True``) runs
through ``_run``: one member after the other, each to the end or to its divergence
(|α| > ``cfg.divergence_alpha_rad`` or NaN: Max α = inf). A batch runs through ``_run_blocks``: the
plant of :data:`BLOCK` members advanced in lockstep (``plant_sim.kernel.advance_block``, the same
arithmetic per member in a vectorisable layout), a block ending when all its members have diverged;
the result is bit-equal to ``_run``'s. With ``record=True`` every member runs on until the cycle at
which the whole batch has diverged, as the reference does, and the per-cycle histories have the
reference's shape (n_cycles_run, B).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from collections.abc import Sequence

import numpy as np
from numba import njit
from numba.core import caching

from flight_sw import kernel as lk
from flight_sw import law_fixed
from flight_sw.params import ParamTable
from plant_sim import kernel as pk
from plant_sim.eom import GAM, N_MODES, N_STATE, Q0, TH
from plant_sim.vehicle import PlantModel

from .transient import HISTORY_SIGNALS, RAD2DEG, TransientConfig, TransientResult, wire_table

# ------------------------------------------------------------------------------ on-disk JIT cache
# numba keys a cached function on the content of ITS OWN source file only, but ``_run`` inlines the
# njit functions of plant_sim/kernel.py and flight_sw/kernel.py: editing those would leave a stale
# ``_run`` in the cache. This locator (used for this file only) stamps the cache with the hash of all
# three files, so a change in any of them recompiles ``_run``.
_THIS_FILE = os.path.abspath(__file__)
_KERNEL_DEPS = (_THIS_FILE, os.path.abspath(pk.__file__), os.path.abspath(lk.__file__))


class _DepsStampMixin:
    def get_source_stamp(self):
        h = hashlib.sha256()
        for path in _KERNEL_DEPS:
            with open(path, "rb") as f:
                h.update(f.read())
        return h.digest()

    @classmethod
    def from_function(cls, py_func, py_file):
        if os.path.abspath(py_file) != _THIS_FILE:
            return None
        return super().from_function(py_func, py_file)


class _UserProvidedDepsLocator(_DepsStampMixin, caching.UserProvidedCacheLocator):
    pass


class _InTreeDepsLocator(_DepsStampMixin, caching.InTreeCacheLocator):
    pass


class _UserWideDepsLocator(_DepsStampMixin, caching.UserWideCacheLocator):
    pass


for _cls in reversed((_UserProvidedDepsLocator, _InTreeDepsLocator, _UserWideDepsLocator)):
    if _cls not in caching.CacheImpl._locator_classes:
        caching.CacheImpl._locator_classes.insert(0, _cls)


# Rows of the wire table: (lsb, min, max) of THETA_M, DV_N, DELTA_M, DELTA_C.
W_THETA_M, W_DV_N, W_DELTA_M, W_DELTA_C = range(4)
WIRE_SIGNALS = (("SENSORS_IMU", "THETA_M"), ("SENSORS_IMU", "DV_N"), ("SENSORS_NOZ", "DELTA_M"),
                 ("ACT_CMD", "DELTA_C"))

#: the control-law backends the kernel compiles (others run on the numpy path)
KERNEL_BACKENDS = ("float64", "fixed")

# the pack of the law a run does not use (typed as the real one, empty)
_NO_LAW = lk.LawPack(np.zeros((0, lk.N_L)), np.zeros((0, 5)), np.zeros((0, 5)), np.zeros((0, 1, 5)))
_NO_FIXED = lk.FixedPack(np.zeros((0, lk.N_F), np.int64), np.zeros((0, 5), np.int64), np.zeros((0, 5), np.int64),
                         np.zeros((0, 1, 5), np.int64), np.zeros((0, 3), np.int64), np.zeros((0, 2)))

# History columns, in HISTORY_SIGNALS order.
_H = {name: i for i, name in enumerate(HISTORY_SIGNALS)}
H_ALPHA, H_ALPHA_W, H_THETA, H_GAMMA, H_DELTA, H_DELTA_C, H_THETA_M, H_DV_N, H_DELTA_M, H_ERROR, \
    H_THETA_LR, H_OMEGA_FB = (_H[n] for n in HISTORY_SIGNALS[:12])
H_Q1 = _H["q1"]  # q1..q7 follow in order
N_H = len(HISTORY_SIGNALS)


@functools.cache
def wire_formats() -> np.ndarray:
    """(4, 3): LSB, minimum and maximum of THETA_M, DV_N, DELTA_M, DELTA_C from the DBC (as
    ``bus_defs.dbc.wire_value`` uses them; offsets must be zero)."""
    from bus_defs.dbc import message

    out = np.empty((4, 3))
    for i, (frame, signal) in enumerate(WIRE_SIGNALS):
        sig = message(frame).get_signal_by_name(signal)
        if sig.offset != 0:
            raise ValueError(f"{frame}.{signal}: the kernel's wire rounding needs a zero offset")
        out[i] = (float(sig.scale), float(sig.minimum), float(sig.maximum))
    return out


@functools.lru_cache(maxsize=16)
def _noise(sigma: tuple[float, float, float], n: int, seed: int, noise: bool) -> np.ndarray:
    a = pk.noise_table(np.array(sigma), n, seed, noise)
    a.setflags(write=False)
    return a


@njit(cache=True)
def wire_round(v, wf, row):
    # bus_defs.dbc.wire_value: clip to [min, max], rint (ties to even), times the LSB
    lsb = wf[row, 0]
    lo = wf[row, 1]
    hi = wf[row, 2]
    if v < lo:
        v = lo
    elif v > hi:
        v = hi
    return np.rint(v / lsb) * lsb


@njit(cache=True)
def _law(fixed, lp, fp, b, s, sw, th_m, dv, d_m):
    """One law cycle of member ``b``: the fixed-point step on ``fp`` (a :class:`flight_sw.kernel.FixedPack`
    as a tuple) and the raw state ``sw`` when ``fixed``, else the float64 step on ``lp`` (a
    :class:`flight_sw.kernel.LawPack`) and ``s``. Returns (δc, e, θ_LR, ω_FB)."""
    if fixed:
        dc, e, theta_lr, omega_fb, _y, _mag, _bucket = lk.fixed_law_values(fp[0], fp[1], fp[2], fp[3], fp[4], fp[5],
                                                                           b, sw, th_m, dv, d_m)
        return dc, e, theta_lr, omega_fb
    dc, e, theta_lr, omega_fb, _y = lk.law_step(lp[0], lp[1], lp[2], lp[3], b, s, th_m, dv, d_m)
    return dc, e, theta_lr, omega_fb


@njit(cache=True)
def _run(p, md, n_sub, n_delay, fixed, lp, fp, noise, n_cycles, quantise, wire, wf, div_alpha,
         record, max_alpha, div_cycle, hist):
    """The fused loop over the batch (the law of :func:`_law`); fills ``max_alpha`` (rad, inf when
    diverged), ``div_cycle`` (the cycle at whose end a member diverged, −1 if never) and, when
    ``record``, ``hist`` (n_cycles, B, N_H)."""
    B = fp[0].shape[0] if fixed else lp[0].shape[0]
    nsec = fp[3].shape[1] if fixed else lp[3].shape[1]
    T = p[pk.P_T]
    x = np.zeros(N_STATE)
    s = np.zeros(lk.S_BEND + 2 * nsec)
    sw = np.zeros(lk.SF_BEND + 4 * nsec, dtype=np.int64)
    work = np.zeros((5, N_STATE))
    alphas = np.zeros(n_sub)
    for b in range(B):
        x[:] = 0.0
        s[:] = 0.0
        sw[:] = 0
        dc_prev = 0.0
        v_prev = 0.0
        amax = 0.0
        div_cycle[b] = -1
        for k in range(n_cycles):
            th_m, v_m, d_m = pk.imu_sample(p, md, x, noise[k, 0], noise[k, 1], noise[k, 2], quantise)
            dv = 0.0 if k == 0 else v_m - v_prev
            v_prev = v_m
            if wire:
                th_m = wire_round(th_m, wf, W_THETA_M)
                dv = wire_round(dv, wf, W_DV_N)
                d_m = wire_round(d_m, wf, W_DELTA_M)
            dc, e, theta_lr, omega_fb = _law(fixed, lp, fp, b, s, sw, th_m, dv, d_m)
            if wire:
                dc = wire_round(dc, wf, W_DELTA_C)
            if record:
                aw = pk.wind_alpha(p, k * T)
                hr = hist[k, b]
                hr[H_ALPHA] = x[TH] - x[GAM] + aw
                hr[H_ALPHA_W] = aw
                hr[H_THETA] = x[TH]
                hr[H_GAMMA] = x[GAM]
                hr[H_DELTA] = x[3]
                hr[H_DELTA_C] = dc
                hr[H_THETA_M] = th_m
                hr[H_DV_N] = dv
                hr[H_DELTA_M] = d_m
                hr[H_ERROR] = e
                hr[H_THETA_LR] = theta_lr
                hr[H_OMEGA_FB] = omega_fb
                for i in range(N_MODES):
                    hr[H_Q1 + i] = x[Q0 + i]
            a = pk.advance_cycle(p, md, n_sub, n_delay, x, k, dc_prev, dc, work, alphas)
            dc_prev = dc
            if not (a <= amax) and amax == amax:  # NaN sticks, as in np.maximum
                amax = a
            if div_cycle[b] < 0 and not (amax <= div_alpha):
                div_cycle[b] = k
                if not record:
                    break
        max_alpha[b] = math.inf if div_cycle[b] >= 0 else amax


@njit(cache=True)
def _run_blocks(p, md, n_sub, n_delay, fixed, lp, fp, noise, n_cycles, quantise, wire, wf, div_alpha,
                block, max_alpha, div_cycle):
    """``_run`` without recording, the plant advanced ``block`` members at a time in lockstep
    (:func:`plant_sim.kernel.advance_block`); the IMU and the law per member, as in ``_run``."""
    B = fp[0].shape[0] if fixed else lp[0].shape[0]
    nsec = fp[3].shape[1] if fixed else lp[3].shape[1]
    for b0 in range(0, B, block):
        M = min(block, B - b0)
        x = np.zeros((N_STATE, M))
        work = np.zeros((5, N_STATE, M))
        tmp = np.zeros((4, M))
        s = np.zeros((M, lk.S_BEND + 2 * nsec))
        sw = np.zeros((M, lk.SF_BEND + 4 * nsec), dtype=np.int64)
        xm = np.zeros(N_STATE)
        dc_prev = np.zeros(M)
        dc_new = np.zeros(M)
        dcs = np.zeros(M)
        v_prev = np.zeros(M)
        amax = np.zeros(M)
        for m in range(M):
            div_cycle[b0 + m] = -1
        alive = M
        for k in range(n_cycles):
            for m in range(M):
                for j in range(N_STATE):
                    xm[j] = x[j, m]
                th_m, v_m, d_m = pk.imu_sample(p, md, xm, noise[k, 0], noise[k, 1], noise[k, 2], quantise)
                dv = 0.0 if k == 0 else v_m - v_prev[m]
                v_prev[m] = v_m
                if wire:
                    th_m = wire_round(th_m, wf, W_THETA_M)
                    dv = wire_round(dv, wf, W_DV_N)
                    d_m = wire_round(d_m, wf, W_DELTA_M)
                dc, _e, _lr, _fb = _law(fixed, lp, fp, b0 + m, s[m], sw[m], th_m, dv, d_m)
                if wire:
                    dc = wire_round(dc, wf, W_DELTA_C)
                dc_new[m] = dc
            pk.advance_block(p, md, n_sub, n_delay, x, k, dc_prev, dc_new, work, tmp, dcs, amax)
            for m in range(M):
                dc_prev[m] = dc_new[m]
                if div_cycle[b0 + m] < 0 and not (amax[m] <= div_alpha):
                    div_cycle[b0 + m] = k
                    alive -= 1
            if alive == 0:
                break
        for m in range(M):
            max_alpha[b0 + m] = math.inf if div_cycle[b0 + m] >= 0 else amax[m]


BLOCK = 64  # members per lockstep block of a batch (batch 1024, ms/run: 8: 0.24, 16: 0.18, 32: 0.14,
# 64: 0.13, 128: 0.13 on this machine)


def simulate_compiled(pm: PlantModel, tables: ParamTable | Sequence[ParamTable],
                      cfg: TransientConfig = TransientConfig(), record: bool = False,
                      block: int | None = None) -> TransientResult:
    """The closed-loop transient for one table or a batch (see the module doc).

    ``block``: members advanced in lockstep (default: one at a time for a single table or when
    recording, :data:`BLOCK` otherwise; the result is the same bit for bit either way)."""
    if cfg.backend not in KERNEL_BACKENDS:
        raise ValueError(f"the kernel compiles the {', '.join(KERNEL_BACKENDS)} law, not {cfg.backend!r}")
    if isinstance(tables, ParamTable):
        tables = [tables]
    if cfg.wire:
        tables = [wire_table(t) for t in tables]
    T = pm.vehicle.timing.sample_period_s
    fixed = cfg.backend == "fixed"
    if fixed:  # = law_fixed.design(tables, T, word_bits), packed, bit for bit
        word_bits = law_fixed.DEFAULT_WORD_BITS if cfg.word_bits is None else cfg.word_bits
        lp, fp = _NO_LAW, lk.pack_fixed_tables(tables, T, word_bits)[1]
    else:  # = lk.pack_law(law.design(tables, T)), bit for bit
        lp, fp = lk.pack_tables(tables, T), _NO_FIXED
    pp = pk.pack_plant(pm, cfg.wind)
    n_cycles = int(round(cfg.wind.duration_s / T))
    noise = _noise(tuple(float(v) for v in pp.sigma), n_cycles, cfg.seed, cfg.noise)
    B = fp.batch if fixed else lp.batch
    max_alpha = np.empty(B)
    div_cycle = np.empty(B, dtype=np.int64)
    hist = np.zeros((n_cycles if record else 0, B, N_H))
    wf = wire_formats() if cfg.wire else np.zeros((4, 3))
    if block is None:
        block = 1 if (record or B == 1) else BLOCK
    if block > 1 and not record:
        _run_blocks(pp.p, pp.md, pp.n_sub, pp.n_delay, fixed, tuple(lp), tuple(fp), noise, n_cycles,
                    bool(cfg.quantise), bool(cfg.wire), wf, float(cfg.divergence_alpha_rad), int(block),
                    max_alpha, div_cycle)
    else:
        _run(pp.p, pp.md, pp.n_sub, pp.n_delay, fixed, tuple(lp), tuple(fp), noise, n_cycles,
             bool(cfg.quantise), bool(cfg.wire), wf, float(cfg.divergence_alpha_rad), bool(record),
             max_alpha, div_cycle, hist)
    diverged = div_cycle >= 0
    result = TransientResult(max_alpha_deg=np.where(diverged, np.inf, max_alpha * RAD2DEG),
                             diverged=diverged)
    if record:
        n_run = n_cycles if not np.all(diverged) else int(div_cycle.max()) + 1
        result.t = np.arange(n_run) * T
        result.history = {name: np.ascontiguousarray(hist[:n_run, :, i])
                          for i, name in enumerate(HISTORY_SIGNALS)}
    return result
