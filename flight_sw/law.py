"""The load-relief autopilot's control law as a pure step function (float64 reference backend).

``step(state, inputs, coeffs) -> (state, outputs)`` runs one 10 ms cycle (spec §2):

1. attitude error        e = θ_c − θ_m
2. load relief           θ_LR = LP_τLR(KV_LR·ΔV_N + KD_LR·δ_m);  x = lim_M(e − θ_LR)
3. rate estimator        θ̇_low = Δθ_m/T;  θ̇_high += c_V·ΔV_N + c_D·δ_m
                         ω̂ = LP_τest(θ̇_low) + (θ̇_high − LP_τest(θ̇_high));  ω_FB = KFB·ω̂
4. forward path          δc = lim_B( D( K_F·(x − ω_FB) ) )

The low-passes are the bilinear images of 1/(τs + 1); D is the w-plane bending filter. Everything is
elementwise over a leading batch axis, so one call can run many parameter sets at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .filters import bilinear_w, lowpass_w, sos_step
from .params import ParamTable


@dataclass(frozen=True)
class LawCoefficients:
    """Difference-equation coefficients for a batch of B parameter tables (arrays of shape (B,))."""

    T: float
    theta_c: np.ndarray
    k_f: np.ndarray
    kfb: np.ndarray
    kv_lr: np.ndarray
    kd_lr: np.ndarray
    c_v: np.ndarray
    c_d: np.ndarray
    mag_limit: np.ndarray
    bucket_limit: np.ndarray
    lr_sos: np.ndarray    # (B, 1, 5)
    est_sos: np.ndarray   # (B, 1, 5)
    bend_sos: np.ndarray  # (B, nsec, 5)

    @property
    def batch(self) -> int:
        return len(self.k_f)


def bending_sos(table: ParamTable) -> np.ndarray:
    """The bending filter of ``table`` as biquad rows."""
    return np.array([bilinear_w(n, d) for n, d in table.bending_sections()])


def design(tables: ParamTable | Sequence[ParamTable], T: float) -> LawCoefficients:
    """Coefficients for one table or a batch of tables (all with the same filter order)."""
    if isinstance(tables, ParamTable):
        tables = [tables]
    if not tables:
        raise ValueError("design() needs at least one parameter table")
    orders = {int(t.filter_order) for t in tables}
    if len(orders) != 1:
        raise ValueError(f"a batch must share one filter order, got {sorted(orders)}")
    col = lambda name: np.array([getattr(t, name) for t in tables], dtype=float)  # noqa: E731
    return LawCoefficients(
        T=T,
        theta_c=col("theta_c"),
        k_f=col("k_f"),
        kfb=col("kfb"),
        kv_lr=col("kv_lr"),
        kd_lr=col("kd_lr"),
        c_v=col("c_v"),
        c_d=col("c_d"),
        mag_limit=col("mag_limit"),
        bucket_limit=col("bucket_limit"),
        lr_sos=np.array([[bilinear_w(*lowpass_w(t.tau_lr, T))] for t in tables]),
        est_sos=np.array([[bilinear_w(*lowpass_w(t.tau_est, T))] for t in tables]),
        bend_sos=np.array([bending_sos(t) for t in tables]),
    )


class LawState(NamedTuple):
    """Internal state of the law for a batch (every field has leading shape (B,))."""

    theta_prev: np.ndarray  # θ_m of the previous cycle
    rate_acc: np.ndarray    # accumulated high-frequency rate θ̇_high
    lr: np.ndarray          # (B, 1, 2) load-relief low-pass
    est_low: np.ndarray     # (B, 1, 2) estimator low-pass of θ̇_low
    est_high: np.ndarray    # (B, 1, 2) estimator low-pass of θ̇_high (its complement is the high-pass)
    bend: np.ndarray        # (B, nsec, 2) bending filter


class LawInputs(NamedTuple):
    theta_m: np.ndarray  # rad
    dv_n: np.ndarray     # ft/s over the last cycle
    delta_m: np.ndarray  # rad


class LawOutputs(NamedTuple):
    delta_c: np.ndarray        # rad, the command
    error: np.ndarray          # e = θ_c − θ_m
    theta_lr: np.ndarray       # load-relief attitude offset
    omega_fb: np.ndarray       # KFB × estimated rate (rad)
    filter_out: np.ndarray     # bending-filter output before the bucket limiter
    mag_limited: np.ndarray    # bool: the magnitude limiter clipped
    bucket_limited: np.ndarray  # bool: the bucket limiter clipped


def initial_state(c: LawCoefficients) -> LawState:
    """Steady state at the start of the transient: every filter at rest, previous θ_m = 0."""
    b = c.batch
    return LawState(
        theta_prev=np.zeros(b),
        rate_acc=np.zeros(b),
        lr=np.zeros((b, 1, 2)),
        est_low=np.zeros((b, 1, 2)),
        est_high=np.zeros((b, 1, 2)),
        bend=np.zeros((b, c.bend_sos.shape[1], 2)),
    )


def step(state: LawState, inp: LawInputs, c: LawCoefficients) -> tuple[LawState, LawOutputs]:
    """One control cycle. Pure: returns the new state and the outputs."""
    theta_m, dv, dm = inp
    e = c.theta_c - theta_m
    theta_lr, lr = sos_step(c.lr_sos, state.lr, c.kv_lr * dv + c.kd_lr * dm)
    x = e - theta_lr
    x_lim = np.clip(x, -c.mag_limit, c.mag_limit)

    rate_low, est_low = sos_step(c.est_sos, state.est_low, (theta_m - state.theta_prev) / c.T)
    acc = state.rate_acc + (c.c_v * dv + c.c_d * dm)
    acc_low, est_high = sos_step(c.est_sos, state.est_high, acc)
    omega_fb = c.kfb * (rate_low + (acc - acc_low))

    u = c.k_f * (x_lim - omega_fb)
    y, bend = sos_step(c.bend_sos, state.bend, u)
    dc = np.clip(y, -c.bucket_limit, c.bucket_limit)

    new = LawState(theta_prev=np.asarray(theta_m, dtype=float) * np.ones(c.batch), rate_acc=acc,
                   lr=lr, est_low=est_low, est_high=est_high, bend=bend)
    out = LawOutputs(delta_c=dc, error=e, theta_lr=theta_lr, omega_fb=omega_fb, filter_out=y,
                     mag_limited=np.abs(x) > c.mag_limit, bucket_limited=np.abs(y) > c.bucket_limit)
    return new, out
