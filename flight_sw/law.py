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

from . import law_cycle
from .law_cycle import NOTCH_SOS, TABLE_COLUMNS, design_filters, float_cycle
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
        """The number of parameter sets (batch members)."""
        return len(self.k_f)


def bending_sos(table: ParamTable) -> np.ndarray:
    """The bending filter of ``table`` as biquad rows."""
    return design(table, 1.0).bend_sos[0]  # the bending filter does not depend on T


def batch(tables: ParamTable | Sequence[ParamTable]) -> tuple[list[ParamTable], int]:
    """The tables of a batch and their one filter order (1 or 4)."""
    if isinstance(tables, ParamTable):
        tables = [tables]
    if not tables:
        raise ValueError("design() needs at least one parameter table")
    orders = {int(t.filter_order) for t in tables}
    if len(orders) != 1:
        raise ValueError(f"a batch must share one filter order, got {sorted(orders)}")
    order = orders.pop()
    if order not in (1, 4):
        raise ValueError(f"filter order must be 1 or 4, got {order}")
    return list(tables), order


def table_values(tables: Sequence[ParamTable]) -> np.ndarray:
    """(B, len(TABLE_COLUMNS)) float64: what a design reads of each table."""
    return np.array([[getattr(t, name) for name in TABLE_COLUMNS] for t in tables], dtype=float)


def design(tables: ParamTable | Sequence[ParamTable], T: float) -> LawCoefficients:
    """Coefficients for one table or a batch of tables (all with the same filter order):
    ``law_cycle.design_filters`` on the batch."""
    tables, order = batch(tables)
    v = table_values(tables).T
    B = v.shape[1]
    rows = lambda sec: np.stack(np.broadcast_arrays(*sec, np.empty(B))[:5], axis=-1)  # noqa: E731 (B, 5)
    with np.errstate(divide="ignore", invalid="ignore"):  # D(0) of a section that is not scaled is unused
        lr, est, first = design_filters(v, order, T)
    bend = [rows(first)] + ([rows(NOTCH_SOS)] if order == 4 else [])
    return LawCoefficients(T=T, **{name: v[i].copy() for i, name in enumerate(TABLE_COLUMNS[:9])},
                           lr_sos=rows(lr)[:, None, :], est_sos=rows(est)[:, None, :], bend_sos=np.stack(bend, axis=1))


def columns(c: LawCoefficients) -> tuple:
    """The scalar coefficients in ``law_cycle.L_*`` order ((B,) arrays, then T)."""
    return (c.theta_c, c.k_f, c.kfb, c.kv_lr, c.kd_lr, c.c_v, c.c_d, c.mag_limit, c.bucket_limit, c.T)


class LawState(NamedTuple):
    """Internal state of the law for a batch (every field has leading shape (B,))."""

    theta_prev: np.ndarray  # θ_m of the previous cycle
    rate_acc: np.ndarray    # accumulated high-frequency rate θ̇_high
    lr: np.ndarray          # (B, 1, 2) load-relief low-pass
    est_low: np.ndarray     # (B, 1, 2) estimator low-pass of θ̇_low
    est_high: np.ndarray    # (B, 1, 2) estimator low-pass of θ̇_high (its complement is the high-pass)
    bend: np.ndarray        # (B, nsec, 2) bending filter


class LawInputs(NamedTuple):
    """One cycle's sensor inputs of the law, one value per batch member."""

    theta_m: np.ndarray  # rad
    dv_n: np.ndarray     # ft/s over the last cycle
    delta_m: np.ndarray  # rad


class LawOutputs(NamedTuple):
    """One cycle's outputs of the law: the command and the intermediate signals telemetry shows."""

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


def state_vector(st: LawState) -> np.ndarray:
    """(B, law_state_size(nsec)): the state in the layout of ``law_cycle`` (a new array)."""
    b = st.theta_prev.shape[0]
    return np.concatenate([np.reshape(a, (b, -1)) for a in st], axis=1)  # LawState's fields in layout order


def state_of(w: np.ndarray) -> LawState:
    """The :class:`LawState` of state vectors ``w`` (B, n) (views)."""
    b = w.shape[0]
    return LawState(theta_prev=w[:, law_cycle.S_THETA_PREV], rate_acc=w[:, law_cycle.S_RATE_ACC],
                    lr=w[:, law_cycle.S_LR:law_cycle.S_LR + 2].reshape(b, 1, 2),
                    est_low=w[:, law_cycle.S_EST_LOW:law_cycle.S_EST_LOW + 2].reshape(b, 1, 2),
                    est_high=w[:, law_cycle.S_EST_HIGH:law_cycle.S_EST_HIGH + 2].reshape(b, 1, 2),
                    bend=w[:, law_cycle.S_BEND:].reshape(b, -1, 2))


def step(state: LawState, inp: LawInputs, c: LawCoefficients) -> tuple[LawState, LawOutputs]:
    """One control cycle. Pure: returns the new state and the outputs (``law_cycle.float_cycle`` on the
    batch: coefficients and state with the batch as their trailing axis)."""
    w = state_vector(state)
    dc, e, theta_lr, omega_fb, y, x = float_cycle(columns(c), c.lr_sos[:, 0].T, c.est_sos[:, 0].T,
                                                  c.bend_sos.transpose(1, 2, 0), w.T, *inp)
    out = LawOutputs(delta_c=dc, error=e, theta_lr=theta_lr, omega_fb=omega_fb, filter_out=y,
                     mag_limited=np.abs(x) > c.mag_limit, bucket_limited=np.abs(y) > c.bucket_limit)
    return state_of(w), out
