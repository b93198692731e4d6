"""The law's linear blocks from its z-domain biquads: the frequency-domain model of the law a backend runs.

:mod:`.frequency` evaluates the law from the table's w-plane forms (the float64 design, exactly).
A backend that runs other coefficients — the fixed-point law runs quantised biquads and gains
(:func:`flight_sw.law_fixed.effective_coefficients`) — is analysed here from its difference-equation
coefficients, a :class:`flight_sw.law.LawCoefficients`, with :func:`flight_sw.filters.eval_z`:

    D = eval_z(bend_sos),  LP_est = eval_z(est_sos),  LP_LR = eval_z(lr_sos),  Δ = 1 − z⁻¹,
    HP_acc = (1 − LP_est(z)) / (1 − z⁻¹).

The accumulator θ̇_high followed by its complementary high-pass is evaluated **as it stands**:
with exact coefficients LP_est(1) = 1 and the pole at z = 1 cancels; with quantised ones
LP_est(1) = 1 + ε (:func:`estimator_dc_error`), so the quantised law keeps a pure integrator of
gain −ε·KFB in the rate feedback (the accumulator leaks ε of its level into ω̂). The numerator is
formed from the coefficient differences (1 − b0, a1 − b1, a2 − b2), so nothing is cancelled
numerically either. ω = 0 is never evaluated (the margin grid starts above it).
"""

from __future__ import annotations

import numpy as np

from flight_sw.backends import DEFAULT_BACKEND, get_backend
from flight_sw.filters import eval_z
from flight_sw.law import LawCoefficients
from flight_sw.params import ParamError, ParamTable
from plant_sim.linear import Y_DELTA, Y_THETA, Y_V

from .frequency import LoopResponse


def law_coefficients(table: ParamTable, T: float, backend: str = DEFAULT_BACKEND,
                     word_bits: int | None = None) -> LawCoefficients:
    """The coefficients backend ``backend`` runs for ``table`` as a float :class:`LawCoefficients`
    (batch 1): the float64 design, or the backend's ``effective_coefficients`` of its own design
    (a :class:`ParamError` for a table the backend cannot run)."""
    module = get_backend(backend)
    kwargs = {} if word_bits is None else {"word_bits": word_bits}
    if kwargs and not hasattr(module, "effective_coefficients"):
        raise ParamError(f"a word length applies to a fixed-point backend only, not {backend!r}")
    coeffs = module.design(table, T, **kwargs)
    effective = getattr(module, "effective_coefficients", None)
    return effective(coeffs) if effective else coeffs


def accumulator_highpass(est_sos: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(1 − LP(z))/(1 − z⁻¹) of the estimator biquad ``est_sos`` (rows [b0, b1, b2, a1, a2]), uncancelled."""
    zi = 1.0 / np.asarray(z, dtype=complex)
    b0, b1, b2, a1, a2 = np.atleast_2d(est_sos)[0]
    num = (1.0 - b0) + ((a1 - b1) + (a2 - b2) * zi) * zi
    return num / ((1.0 + (a1 + a2 * zi) * zi) * (1.0 - zi))


def estimator_dc_error(est_sos: np.ndarray) -> float:
    """ε = LP(1) − 1 of the estimator biquad: the fraction of the accumulator's level that the
    complementary high-pass lets through (0 for the exact design)."""
    b0, b1, b2, a1, a2 = np.atleast_2d(est_sos)[0]
    return float((b0 + b1 + b2) / (1.0 + a1 + a2) - 1.0)


def law_terms_z(c: LawCoefficients, z: np.ndarray) -> dict[str, np.ndarray]:
    """The law's linear blocks at ``z`` from its biquads (the keys of :func:`.frequency.law_terms`)."""
    z = np.asarray(z, dtype=complex)
    return {"D": eval_z(c.bend_sos[0], z), "lp_est": eval_z(c.est_sos[0], z), "lp_lr": eval_z(c.lr_sos[0], z),
            "diff": 1.0 - 1.0 / z, "hp_acc": accumulator_highpass(c.est_sos[0], z)}


def combine_z(h: np.ndarray, c: LawCoefficients, z: np.ndarray) -> LoopResponse:
    """The loop L = K_F·D·G from the plant responses ``h`` (rows θ_IMU, v_IMU, δ at ``z``) and the
    coefficients ``c`` (the formulae of :func:`.frequency.combine`, blocks from :func:`law_terms_z`)."""
    h_th, h_v, h_d = h[Y_THETA], h[Y_V], h[Y_DELTA]
    t = law_terms_z(c, z)
    k = {name: float(getattr(c, name)[0]) for name in ("k_f", "kfb", "kv_lr", "kd_lr", "c_v", "c_d")}
    dv = t["diff"] * h_v
    theta_lr = t["lp_lr"] * (k["kv_lr"] * dv + k["kd_lr"] * h_d)
    omega_hat = t["lp_est"] * t["diff"] / c.T * h_th + t["hp_acc"] * (k["c_v"] * dv + k["c_d"] * h_d)
    g = h_th + theta_lr + k["kfb"] * omega_hat
    return LoopResponse(z=z, loop=k["k_f"] * t["D"] * g, filter=t["D"], plant=np.stack([h_th, h_v, h_d]))
