"""Compiled closed-loop transient: :func:`acldt_opt.transient.simulate` as one numba loop.

``simulate_compiled(pm, tables, cfg, record=False)`` has the signature and the result of
:func:`acldt_opt.transient.simulate` (which stays the readable numpy reference) and reproduces it to
rounding: the plant cycle of :mod:`plant_sim.kernel` and the law step of :mod:`flight_sw.kernel` —
the float64 law (``law_step``) or, for ``cfg.backend == "fixed"``, the fixed-point law
(``fixed_law_step``, bit for bit :func:`flight_sw.law_fixed.step`, at ``cfg.word_bits``),
the IMU noise drawn by numpy with the same seeded stream (:func:`plant_sim.kernel.noise_table`) and
passed in, and ``cfg.wire`` (binary32 parameter table, DBC wire rounding of θ_m, ΔV_N, δ_m and δc:
clamp to the DBC range, nearest LSB, ties to even — the LSBs and ranges are read from the DBC once).

Batch members are independent (they share only the noise). Every run goes through ONE loop, ``_run``:
the plant of :data:`BLOCK` members (or fewer: a single table is a block of one) advanced in lockstep
(``plant_sim.kernel.advance_block``, the one compiled plant form), the IMU and the law per member, a
block ending when all its members have diverged (|α| > ``cfg.divergence_alpha_rad`` or NaN: Max α =
inf); the result is bit-equal for every block size. With ``record=True`` every member runs on to the
end, and the per-cycle histories are cut at the cycle at which the whole batch has diverged, as the
reference does: shape (n_cycles_run, B).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from collections.abc import Sequence

import numpy as np
from numba import njit

from flight_sw import kernel as lk
from flight_sw import law_cycle, law_fixed
from flight_sw.params import ParamTable
from plant_sim import eom
from plant_sim import kernel as pk
from plant_sim.eom import DEL, GAM, N_MODES, N_STATE, Q0, TH
from plant_sim.vehicle import PlantModel

from .transient import HISTORY_SIGNALS, RAD2DEG, TransientConfig, TransientResult, wire_table

# ------------------------------------------------------------------------------ on-disk JIT cache
# numba keys a cached function on ITS OWN source file only (mtime and size), but ``_run`` takes the
# compiled code of plant_sim/kernel.py and flight_sw/kernel.py (with flight_sw/law_cycle.py, the law's
# one definition, and the constants of plant_sim/eom.py) into its own: editing one of those would
# leave a stale ``_run`` in the cache. So ``_run`` carries
# :data:`_DEPS_STAMP`, a hash of those sources, as a compile-time constant (numba freezes module
# globals into the machine code, and a cached ``_run`` keeps the value it was compiled with) and
# compares it with the stamp the caller passes (computed from the files at import): a ``_run``
# compiled from other sources returns False at once, and :func:`_call_fresh` then recompiles it
# (``Dispatcher.recompile``, which empties its cache index first) and calls again. Public numba
# API only; tests/test_kernel_cache.py holds the scheme on a callee edited between two processes.
_KERNEL_DEPS = tuple(os.path.abspath(m.__file__) for m in (pk, lk, law_cycle, eom))


def deps_stamp(paths: Sequence[str]) -> int:
    """A signed 64-bit hash of the contents of ``paths`` (in order), for baking into compiled code."""
    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            h.update(f.read())
    return int.from_bytes(h.digest()[:8], "little", signed=True)


_DEPS_STAMP = deps_stamp(_KERNEL_DEPS)


def _call_fresh(kernel, stamp: int, *args) -> None:
    """``kernel(stamp, *args)``; once more after ``kernel.recompile()`` if the cached machine code was
    compiled from other dependency sources (it returns False without touching its arguments)."""
    if not kernel(stamp, *args):
        kernel.recompile()
        if not kernel(stamp, *args):
            raise RuntimeError(f"{kernel.__name__}: the recompiled kernel does not carry the dependency stamp")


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


@njit  # not cached by itself: compiled into ``_run`` (whose cache carries the dependency stamp)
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


@njit  # compiled into ``_run``, as ``_law``
def _record(hr, p, t, x, dc, th_m, dv, d_m, e, theta_lr, omega_fb):
    """One member's history row of cycle k (state ``x`` (N_STATE,) at t = ``t``)."""
    aw = pk.wind_alpha(p, t)
    hr[H_ALPHA] = x[TH] - x[GAM] + aw
    hr[H_ALPHA_W] = aw
    hr[H_THETA] = x[TH]
    hr[H_GAMMA] = x[GAM]
    hr[H_DELTA] = x[DEL]
    hr[H_DELTA_C] = dc
    hr[H_THETA_M] = th_m
    hr[H_DV_N] = dv
    hr[H_DELTA_M] = d_m
    hr[H_ERROR] = e
    hr[H_THETA_LR] = theta_lr
    hr[H_OMEGA_FB] = omega_fb
    for i in range(N_MODES):
        hr[H_Q1 + i] = x[Q0 + i]


@njit(cache=True)
def _run(stamp, p, md, n_sub, n_delay, fixed, lp, fp, noise, n_cycles, quantise, wire, wf, div_alpha,
         record, block, max_alpha, div_cycle, hist):
    """The fused loop over the batch (the law of :func:`_law`), the plant advanced ``block`` members
    at a time in lockstep (:func:`plant_sim.kernel.advance_block`; a single run is a block of one),
    the IMU and the law per member. Fills ``max_alpha`` (rad, inf when diverged), ``div_cycle`` (the
    cycle at whose end a member diverged, −1 if never) and, when ``record``, ``hist`` (n_cycles, B,
    N_H); a block ends when all its members have diverged, unless ``record``. Returns False, touching
    nothing, when ``stamp`` is not the :data:`_DEPS_STAMP` this machine code was compiled with."""
    if stamp != _DEPS_STAMP:
        return False
    B = fp[0].shape[0] if fixed else lp[0].shape[0]
    nsec = fp[3].shape[1] if fixed else lp[3].shape[1]
    T = p[pk.P_T]
    for b0 in range(0, B, block):
        M = min(block, B - b0)
        x = np.zeros((N_STATE, M))
        work = np.zeros((5, N_STATE, M))
        tmp = np.zeros((4, M))
        no_alphas = np.zeros((0, M))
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
                dc, e, theta_lr, omega_fb = _law(fixed, lp, fp, b0 + m, s[m], sw[m], th_m, dv, d_m)
                if wire:
                    dc = wire_round(dc, wf, W_DELTA_C)
                dc_new[m] = dc
                if record:
                    _record(hist[k, b0 + m], p, k * T, xm, dc, th_m, dv, d_m, e, theta_lr, omega_fb)
            # M == 1: the kernel's build with the block's width known (plant_sim.kernel.advance_block)
            pk.advance_block(p, md, n_sub, n_delay, x, k, dc_prev, dc_new, work, tmp, dcs, amax, no_alphas, M == 1)
            for m in range(M):
                dc_prev[m] = dc_new[m]
                if div_cycle[b0 + m] < 0 and not (amax[m] <= div_alpha):
                    div_cycle[b0 + m] = k
                    alive -= 1
            if alive == 0 and not record:
                break
        for m in range(M):
            max_alpha[b0 + m] = math.inf if div_cycle[b0 + m] >= 0 else amax[m]
    return True


BLOCK = 64  # members per lockstep block of a batch (batch 1024, ms/run: 8: 0.24, 16: 0.18, 32: 0.14,
# 64: 0.13, 128: 0.13 on this machine)


def simulate_compiled(pm: PlantModel, tables: ParamTable | Sequence[ParamTable],
                      cfg: TransientConfig = TransientConfig(), record: bool = False,
                      block: int | None = None) -> TransientResult:
    """The closed-loop transient for one table or a batch (see the module doc).

    ``block``: members advanced in lockstep (default :data:`BLOCK`; a single table is a block of
    one; the result is the same bit for bit for every block size)."""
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
    block = BLOCK if block is None else int(block)
    if block < 1:
        raise ValueError(f"block must be at least 1, not {block}")
    _call_fresh(_run, _DEPS_STAMP, pp.p, pp.md, pp.n_sub, pp.n_delay, fixed, tuple(lp), tuple(fp), noise,
                n_cycles, bool(cfg.quantise), bool(cfg.wire), wf, float(cfg.divergence_alpha_rad), bool(record),
                block, max_alpha, div_cycle, hist)
    diverged = div_cycle >= 0
    result = TransientResult(max_alpha_deg=np.where(diverged, np.inf, max_alpha * RAD2DEG),
                             diverged=diverged)
    if record:
        n_run = n_cycles if not np.all(diverged) else int(div_cycle.max()) + 1
        result.t = np.arange(n_run) * T
        result.history = {name: np.ascontiguousarray(hist[:n_run, :, i])
                          for i, name in enumerate(HISTORY_SIGNALS)}
    return result
