"""SciPy's ``expm`` against the project's former own Padé-13 kernel, on the matrices the code uses.

The project once carried ``acldt_opt/analysis/_expm.py`` (scaling and squaring with the [13/13] Padé
approximant, Higham 2005) because SciPy's ``expm`` was said to cost ~26 ms for a 22×22 matrix. This
script times both side by side in one process on the actual augmented matrices of the zero-order-hold
discretisation — ``frequency.zoh`` on the plant with one input (21×21) and the linear transient's
plant with the wind state and two inputs (23×23), at the hold intervals T − d and (if nonzero) d of
both flight conditions — and prints the median and the 95th percentile of many calls, and the
largest difference between the two results. The former kernel is kept below for this comparison.

Usage: ``python tools/bench_expm.py [--calls N]`` (set ``OPENBLAS_NUM_THREADS=1`` to see the effect
of BLAS threading on the tail).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.linalg import expm as scipy_expm

from plant_sim.eom import N_STATE
from plant_sim.linear import linearise
from plant_sim.vehicle import default_vehicle, plant_model

_B = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
      129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
      40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


def pade13_expm(a: np.ndarray) -> np.ndarray:
    """The former ``acldt_opt/analysis/_expm.py``, verbatim."""
    a = np.asarray(a, dtype=float)
    n = a.shape[0]
    norm = float(np.max(np.sum(np.abs(a), axis=0))) if n else 0.0
    s = max(0, int(math.ceil(math.log2(norm / _THETA13)))) if norm > _THETA13 else 0
    a = a / (2.0 ** s)
    ident = np.eye(n)
    a2 = a @ a
    a4 = a2 @ a2
    a6 = a2 @ a4
    b = _B
    u = a @ (a6 @ (b[13] * a6 + b[11] * a4 + b[9] * a2) + b[7] * a6 + b[5] * a4 + b[3] * a2 + b[1] * ident)
    v = a6 @ (b[12] * a6 + b[10] * a4 + b[8] * a2) + b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * ident
    r = np.linalg.solve(v - u, v + u)
    for _ in range(s):
        r = r @ r
    return r


def matrices() -> dict[str, np.ndarray]:
    """The augmented ZOH matrices M·t whose exponential the code takes."""
    vehicle = default_vehicle()
    out = {}
    for cond in vehicle.conditions:
        pm = plant_model(vehicle, cond.name)
        lin = linearise(pm)
        T, d = vehicle.timing.sample_period_s, vehicle.timing.computation_delay_s
        n = lin.a.shape[0]
        m1 = np.zeros((n + 1, n + 1))  # frequency response: x, one input δ
        m1[:n, :n], m1[:n, n] = lin.a, lin.b
        a = np.zeros((N_STATE + 1, N_STATE + 1))  # linear transient: x and the wind state, inputs δc, r
        a[:N_STATE, :N_STATE], a[:N_STATE, N_STATE] = lin.a, lin.e
        m2 = np.zeros((N_STATE + 3, N_STATE + 3))
        m2[: N_STATE + 1, : N_STATE + 1] = a
        m2[:N_STATE, N_STATE + 1] = lin.b
        m2[N_STATE, N_STATE + 2] = 1.0
        for label, t in (("T-d", T - d), ("d", d)):
            if t > 0:
                out[f"{cond.name} frequency {m1.shape[0]}x{m1.shape[0]} t={label}"] = m1 * t
                out[f"{cond.name} transient {m2.shape[0]}x{m2.shape[0]} t={label}"] = m2 * t
    return out


def timings(f, a: np.ndarray, calls: int) -> np.ndarray:
    f(a)  # warm-up
    ts = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        f(a)
        ts[i] = time.perf_counter() - t0
    return ts * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000, help="calls per matrix and method (default 2000)")
    args = ap.parse_args(argv)
    print(f"{'matrix':<34} {'scipy med':>10} {'p95':>8} {'pade13 med':>11} {'p95':>8}  {'max |diff|/max':>14}  (ms)")
    for name, a in matrices().items():
        s = timings(scipy_expm, a, args.calls)
        p = timings(pade13_expm, a, args.calls)
        ref = scipy_expm(a)
        rel = float(np.max(np.abs(pade13_expm(a) - ref)) / np.max(np.abs(ref)))
        print(f"{name:<34} {np.median(s):>10.4f} {np.percentile(s, 95):>8.4f} "
              f"{np.median(p):>11.4f} {np.percentile(p, 95):>8.4f}  {rel:>14.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
