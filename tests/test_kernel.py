"""The compiled transient kernel and the batched margin refinement against the readable references.

The numpy transient (``acldt_opt.analysis.transient.simulate``) is the reference. Its single runs are matched
to :data:`REL` relative. On an Intel host they agree bit for bit (the kernel's mode sums use one fused
multiply-add per term in index order, as OpenBLAS's Haswell/SkylakeX dgemv does for one state); on an
AMD EPYC host OpenBLAS's Zen kernels sum in another order, and 16 December 2026 measured up to
1.5e-11 relative on Max α (case 6 initial with sensor noise). A physics or law error moves Max α by
1e-6 or more, so 1e-9 separates the two by three orders of magnitude either way. A numpy BATCH sums the
mode products in another order, so numpy's own batch and single runs differ at rounding level (and a
rounding difference can move an accelerometer pulse: up to ~1e-7 relative on Max α has been seen);
a kernel batch is therefore held to the numpy single runs of its members, and to the numpy batch only
for the diverged flags.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PUBLISHED_POINTS, point_table

from acldt_opt.analysis.cases import fsw_table, get_case
from acldt_opt.analysis.kernel_transient import simulate_compiled, wire_formats
from acldt_opt.analysis.margins import MarginEngine, load_bands
from acldt_opt.analysis.transient import HISTORY_SIGNALS, TransientConfig, simulate
from plant_sim.eom import N_STATE
from plant_sim.imu import ImuSampler, SensorConfig
from plant_sim.kernel import CompiledPlantCycle, advance_block, noise_table, pack_plant
from plant_sim.plant import PlantCycle
from plant_sim.wind import DESIGN_WIND

NOISE_ON = TransientConfig(seed=1)
NOISE_OFF = TransientConfig(noise=False)


#: the kernel-vs-numpy bound on Max α (relative): summation order only, see the module doc
REL = 1e-9


def _rel(a, b):
    return np.max(np.abs(np.asarray(a) / np.asarray(b) - 1.0))


@pytest.mark.parametrize("cfg", [NOISE_ON, NOISE_OFF], ids=["noise_seed1", "noise_off"])
@pytest.mark.parametrize("n,point", PUBLISHED_POINTS)
def test_published_points_max_alpha(vehicle, n, point, cfg):
    pm, table = point_table(vehicle, n, point)
    ref = simulate(pm, table, cfg)
    got = simulate_compiled(pm, table, cfg)
    assert not got.diverged[0] and not ref.diverged[0]
    assert _rel(got.max_alpha_deg, ref.max_alpha_deg) <= REL


@pytest.mark.parametrize("n,point", [(1, "initial"), (3, "final"), (6, "initial")])
def test_wire_mode_max_alpha(vehicle, n, point):
    pm, table = point_table(vehicle, n, point)
    cfg = TransientConfig(wire=True)
    ref = simulate(pm, table, cfg)
    got = simulate_compiled(pm, table, cfg)
    assert _rel(got.max_alpha_deg, ref.max_alpha_deg) <= REL
    # the wire changes the result (it is not silently ignored)
    assert got.max_alpha_deg[0] != simulate_compiled(pm, table, NOISE_ON).max_alpha_deg[0]


def test_wire_rounding_equals_the_dbc_wire_value():
    from acldt_opt.analysis.kernel_transient import WIRE_SIGNALS, wire_round
    from bus_defs.dbc import wire_value

    wf = wire_formats()
    rng = np.random.default_rng(3)
    for row, (frame, signal) in enumerate(WIRE_SIGNALS):
        lsb, lo, hi = wf[row]
        v = np.concatenate([rng.uniform(2 * lo, 2 * hi, 200), (np.arange(-20, 21) + 0.5) * lsb, [lo, hi]])
        ref = wire_value(frame, signal, v)
        got = np.array([wire_round(float(x), wf, row) for x in v])
        assert got.tobytes() == np.asarray(ref, dtype=float).tobytes(), signal


def _perturbed_tables(vehicle, n, count, seed, unstable=(), sigma=0.2):
    case = get_case(n)
    pm, _ = point_table(vehicle, n, "initial")
    rng = np.random.default_rng(seed)
    base = dict(case.point("initial").params)
    tables = []
    while len(tables) < count:
        d = dict(base)
        for k in case.free_names:
            d[k] = d[k] * float(np.exp(rng.normal(0.0, sigma)))
        try:
            tables.append(fsw_table(case, d, pm))
        except ValueError:  # out of a parameter's range: draw again
            continue
    for changes in unstable:
        d = dict(base)
        d.update(changes)
        tables.append(fsw_table(case, d, pm))
    return pm, tables


@pytest.mark.parametrize("n,cfg", [(3, NOISE_ON), (1, NOISE_OFF)], ids=["case3_noise", "case1_clean"])
def test_random_batch_matches_single_reference_runs(vehicle, n, cfg):
    unstable = ({"k_f": 0.3}, {"k_f": 9.0})
    pm, tables = _perturbed_tables(vehicle, n, 4, seed=10 + n, unstable=unstable)
    got = simulate_compiled(pm, tables, cfg)
    singles = [simulate(pm, t, cfg) for t in tables]
    ref = np.array([s.max_alpha_deg[0] for s in singles])
    ref_div = np.array([s.diverged[0] for s in singles])
    assert np.array_equal(got.diverged, ref_div)
    assert got.diverged[-2:].all() and not got.diverged[:-2].any()
    assert np.all(np.isinf(got.max_alpha_deg[got.diverged]))
    fin = ~ref_div
    # a draw the loop barely holds (Max α tens of degrees: a slowly growing oscillation) amplifies the
    # last bits of the two paths' sums; the well-conditioned runs agree to REL
    held = fin & (ref < 5.0)
    assert held.sum() >= 2
    assert _rel(got.max_alpha_deg[held], ref[held]) <= REL
    assert _rel(got.max_alpha_deg[fin], ref[fin]) <= 1e-6
    # and the numpy batch path agrees on which members diverged
    assert np.array_equal(simulate(pm, tables, cfg).diverged, got.diverged)


@pytest.mark.parametrize("cfg", [NOISE_ON, TransientConfig(wire=True)], ids=["noise", "wire"])
def test_lockstep_blocks_equal_member_by_member_runs(vehicle, cfg):
    # 70 members: one full block of 64 and a remainder, some of them diverging
    pm, tables = _perturbed_tables(vehicle, 3, 66, seed=4, sigma=0.4, unstable=({"k_f": 0.3}, {"k_f": 9.0}))
    one = simulate_compiled(pm, tables, cfg, block=1)
    blocks = simulate_compiled(pm, tables, cfg)
    assert 2 <= one.diverged.sum() < len(tables)
    assert np.array_equal(one.diverged, blocks.diverged)
    assert one.max_alpha_deg.tobytes() == blocks.max_alpha_deg.tobytes()


def test_recorded_histories(vehicle):
    pm, table = point_table(vehicle, 4, "final")
    ref = simulate(pm, table, NOISE_ON, record=True)
    got = simulate_compiled(pm, table, NOISE_ON, record=True)
    assert np.array_equal(got.t, ref.t)
    assert set(got.history) == set(HISTORY_SIGNALS)
    for k in HISTORY_SIGNALS:
        assert got.history[k].shape == ref.history[k].shape, k
        np.testing.assert_allclose(got.history[k], ref.history[k], rtol=1e-12, atol=HISTORY_ATOL, err_msg=k)


# Sensor noise on, the two paths differ at rounding level (the module doc), and a rounding difference can
# move one accelerometer pulse (2^-8 ft/s) at a quantiser step: the histories then differ by what one
# pulse does to the loop (measured 8e-8 rad of α, 1e-7 of θ), bounded here; an error of the physics or
# the law moves them by 1e-5 or more.
HISTORY_ATOL = 1e-6


def test_recorded_histories_of_an_all_diverged_batch_stop_where_the_reference_stops(vehicle):
    pm, table = point_table(vehicle, 3, "initial", k_f=0.3)
    ref = simulate(pm, table, NOISE_OFF, record=True)
    got = simulate_compiled(pm, table, NOISE_OFF, record=True)
    assert got.diverged[0] and ref.diverged[0]
    assert got.history["alpha"].shape == ref.history["alpha"].shape
    np.testing.assert_allclose(got.history["alpha"], ref.history["alpha"], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("n", [1, 3])
def test_pack_tables_is_bit_equal_to_law_design(vehicle, n):
    from flight_sw import law
    from flight_sw.kernel import pack_law, pack_tables

    pm, tables = _perturbed_tables(vehicle, n, 200, seed=n, sigma=0.5)
    tables = [t.replace(filter_unit_dc=0.0) if i % 3 == 0 else t for i, t in enumerate(tables)]
    T = pm.vehicle.timing.sample_period_s
    ref = pack_law(law.design(tables, T))
    got = pack_tables(tables, T)
    for name, a, b in zip(ref._fields, ref, got):
        assert a.shape == b.shape and a.tobytes() == b.tobytes(), name


def test_noise_table_is_the_imu_samplers_stream(pm_nominal):
    pack = pack_plant(pm_nominal, DESIGN_WIND)
    table = noise_table(pack.sigma, 50, seed=7)
    s = ImuSampler(pm_nominal, SensorConfig(seed=7))
    draws = np.array([s.draw_noise() for _ in range(50)])
    assert table.tobytes() == draws.tobytes()


def test_compiled_plant_cycle_equals_the_numpy_cycle(pm_nominal):
    ref = PlantCycle(pm_nominal, DESIGN_WIND)
    cc = CompiledPlantCycle(pm_nominal, DESIGN_WIND)
    x_ref = ref.initial_state((1,))
    x = cc.initial_state()
    rng = np.random.default_rng(0)
    dc_prev = 0.0
    for k in range(60):
        dc = float(rng.uniform(-0.15, 0.15))  # beyond the deflection limit: the stops are exercised
        x_ref, alphas = ref.advance(x_ref, k, dc_prev, dc)
        x, amax = cc.advance(x, k, dc_prev, dc)
        dc_prev = dc
        np.testing.assert_allclose(x, x_ref[0], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(cc.alphas, [a[0] for a in alphas], rtol=1e-12, atol=1e-15)
        assert amax == max(abs(a[0]) for a in alphas)


def test_a_block_of_members_is_its_members_stepped_one_at_a_time(pm_nominal):
    """The one compiled plant form: a block of M members in lockstep equals each member stepped as a
    block of one (CompiledPlantCycle), bit for bit — state, α at every step end, Max |α|."""
    M = 3
    ones = [CompiledPlantCycle(pm_nominal, DESIGN_WIND) for _ in range(M)]
    pk = ones[0].pack
    x = np.zeros((N_STATE, M))
    work, tmp, dcs = np.zeros((5, N_STATE, M)), np.zeros((4, M)), np.zeros(M)
    alphas = np.zeros((pk.n_sub, M))
    xs = [c.initial_state() for c in ones]
    rng = np.random.default_rng(2)
    dc_prev = np.zeros(M)
    for k in range(80):
        dc = rng.uniform(-0.15, 0.15, M)
        amax = np.zeros(M)
        advance_block(pk.p, pk.md, pk.n_sub, pk.n_delay, x, k, dc_prev, dc, work, tmp, dcs, amax, alphas, False)
        for m, c in enumerate(ones):
            _, a = c.advance(xs[m], k, dc_prev[m], dc[m])
            assert xs[m].tobytes() == x[:, m].tobytes() and a == amax[m]
            assert c.alphas.tobytes() == alphas[:, m].tobytes()
        dc_prev = dc


# ---------------------------------------------------------------------------------------- margins


@pytest.fixture(scope="module")
def margin_engines(vehicle):
    return {n: MarginEngine(point_table(vehicle, n, "initial")[0], load_bands(n)) for n in range(1, 7)}


@pytest.mark.parametrize("n,point", PUBLISHED_POINTS)
def test_batched_margins_equal_the_scalar_refinement(vehicle, margin_engines, n, point):
    _, table = point_table(vehicle, n, point)
    eng = margin_engines[n]
    assert eng.refine == "batch"
    new = eng.margins(table)
    ref = eng.margins_scalar(table)
    assert new.pmb_gain_stabilised == ref.pmb_gain_stabilised
    for m in ("gml", "pmr", "gmh", "pmb", "gmb"):
        a, b = getattr(new, m), getattr(ref, m)
        assert (a is None) == (b is None), m
        if a is not None:
            assert abs(a - b) <= 1e-6, (m, a, b)
    assert set(new.crossings) == set(ref.crossings)
    for k in ref.crossings:
        assert len(new.crossings[k]) == len(ref.crossings[k]), k
        for c_new, c_ref in zip(new.crossings[k], ref.crossings[k]):
            assert abs(c_new.gain_db - c_ref.gain_db) <= 1e-6
            if k == "gmb":
                # the reference's bounded Brent search stops at a tolerance of √eps·ω + xatol/3
                # (~2e-6 rad/s at 120 rad/s) on the flat peak, so the phase there (not a margin) is
                # uncertain by dφ/dω·2e-6 (~1.4e-4 deg seen); the batched peak is the higher one
                assert abs(c_new.omega - c_ref.omega) <= 1.5e-8 * c_ref.omega + 1e-7
                assert abs(c_new.phase_deg - c_ref.phase_deg) <= 1e-3
                assert c_new.gain_db >= c_ref.gain_db - 1e-9
            else:
                assert abs(c_new.omega - c_ref.omega) <= 1e-8 * c_ref.omega + 1e-6
                assert abs(c_new.phase_deg - c_ref.phase_deg) <= 1e-6


def test_scalar_engine_is_the_reference_path(vehicle):
    pm, table = point_table(vehicle, 2, "final")
    eng = MarginEngine(pm, load_bands(2), refine="scalar")
    assert eng.margins(table).as_dict() == eng.margins_scalar(table).as_dict()
    with pytest.raises(ValueError):
        MarginEngine(pm, load_bands(2), refine="fast")


@pytest.mark.slow  # over 4 s here: out of the inner loop (docs/testing.md)
def test_the_compiled_law_cycles_are_inlined_into_their_caller():
    """The law cycles compile into their caller's own function, helpers included (flight_sw/kernel.py:
    ``register_jitable(inline="always")``): a call to a separate law_cycle function takes every array
    view by reference count (atomic NRT_incref/decref pairs), which cost 1.6x on the float64 step and
    1.9x on the fixed one while the cycles were calls."""
    import re

    from numba import njit

    from flight_sw import kernel as lk
    from flight_sw import law_cycle
    from flight_sw.params import default_table

    @njit
    def float_step(scal, lr, est, bend, s):  # uncached: inspect_llvm needs the code compiled here
        return law_cycle.float_cycle(scal[0], lr[0], est[0], bend[0], s, 0.1, 0.2, 0.3)

    @njit
    def fixed_step(scal, lr, est, bend, fmt, fsc, s):
        return law_cycle.fixed_values(scal[0], lr[0], est[0], bend[0], fmt, fsc, s, 0.1, 0.2, 0.3)

    p = lk.pack_tables([default_table()], 0.01)
    float_step(p.scal, p.lr, p.est, p.bend, lk.initial_state(p)[0])
    fp = lk.pack_fixed_tables([default_table()], 0.01)[1]
    fixed_step(fp.scal, fp.lr, fp.est, fp.bend, fp.fmt, fp.fsc, np.zeros(lk.fixed_state_size(fp.nsec), np.int64))
    for f in (float_step, fixed_step):
        ir = f.inspect_llvm(f.signatures[0])
        assert not re.search(r"\b(call|define)\b[^\n]*@_ZN\d*flight_sw\d+law_cycle", ir), f.__name__
