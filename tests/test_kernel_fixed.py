"""The compiled fixed-point law (flight_sw.kernel: fixed_law_step, FIXED_KERNEL) and the compiled transient
with the fixed law, held to the readable references bit for bit (docs/kernel.md KRN-F*, docs/fixed_point.md).

The reference is :mod:`flight_sw.law_fixed` (numpy). The compiled step must give the same δc words, the
same outputs, the same state words and the same saturation counters, cycle by cycle: on the canned inputs
of the goldens (both limiters, the chirp through the bending filter's resonance, inputs beyond their
ranges) for every published point, on random input sequences (extremes, NaN, ±inf, rounding ties) at
every word length, and in batches.

The compiled transient is held to the numpy ``simulate`` with the same law: bit for bit when both fly the
plant process's compiled cycle (what the bus runs), and close (1e-6 relative on Max α) against the numpy
plant cycle, whose BLAS mode sums round differently from the kernel's on some CPUs (docs/kernel.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import PUBLISHED_POINTS, point_table
from hypothesis import given, settings
from hypothesis import strategies as st

from acldt_opt.analysis import quantisation as qz
from acldt_opt.analysis import transient as tr
from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.analysis.evaluator import InProcessEvaluator
from acldt_opt.analysis.kernel_transient import KERNEL_BACKENDS, simulate_compiled
from acldt_opt.analysis.transient import HISTORY_SIGNALS, TransientConfig, simulate
from flight_sw import kernel as lk
from flight_sw import law, law_fixed
from flight_sw.backends import COMPILED, LawBackend, get_backend, get_compiled_backend
from flight_sw.errors import ParamError
from flight_sw.params import default_table
from plant_sim.kernel import CompiledCycle
from plant_sim.vehicle import default_vehicle

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden" / "fixed_law_delta_c.npz"
T = 0.01
K = lk.FIXED_KERNEL
NUMPY_PLANT_REL = 1e-6  # compiled vs numpy plant cycle, Max α (the law steps themselves are bit for bit)


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def _lockstep(tables, inputs, word_bits=32):
    """Step the reference and the compiled law side by side over ``inputs`` (n cycles of (θ_m, ΔV_N, δ_m),
    each a scalar or (B,)), asserting every output, state word and counter equal at every cycle; returns
    the last reference state."""
    ref_c = law_fixed.design(tables, T, word_bits)
    c = K.design(tables, T, word_bits)
    s_ref, s = law_fixed.initial_state(ref_c), K.initial_state(c)
    for k, inp in enumerate(inputs):
        li = law.LawInputs(*inp)
        before = s.words.copy()
        s_ref, o_ref = law_fixed.step(s_ref, li, ref_c)
        s_new, o = K.step(s, li, c)
        assert _same(s.words, before), "the compiled step is pure"
        s = s_new
        for name, a, b in zip(o_ref._fields, o_ref, o):
            assert _same(a, b), (k, name, a, b)
        got = s.to_state()
        for name, a, b in zip(s_ref._fields, s_ref, got):
            assert _same(a, b), (k, name, a, b)
        assert _same(lk.FixedWords.from_state(s_ref).words, s.words)
    return s_ref


def test_the_registry_hands_out_the_compiled_fixed_law():
    assert COMPILED == {"fixed": "flight_sw.kernel:FIXED_KERNEL"}
    assert get_compiled_backend("fixed") is K and isinstance(K, LawBackend)
    assert get_compiled_backend("float64") is get_backend("float64")  # no compiled float64 backend: numpy
    assert K.reference is get_backend("fixed") is law_fixed
    assert set(KERNEL_BACKENDS) == {"float64", "fixed"}


@pytest.mark.parametrize("n,point", PUBLISHED_POINTS)
def test_canned_inputs_give_every_word_and_counter_bit_for_bit(vehicle, n, point):
    _, table = point_table(vehicle, n, point)
    inp = qz.canned_inputs(T)
    seq = list(zip(inp["theta_m"], inp["dv_n"], inp["delta_m"]))
    s = _lockstep(table, seq)
    sat = dict(zip(law_fixed.SATURATION_SIGNALS, s.saturations[0]))
    assert min(sat["theta_m"], sat["dv_n"], sat["delta_m"]) > 0  # the inputs beyond their ranges were met


GOLD = np.load(GOLDEN) if GOLDEN.exists() else None


@pytest.mark.parametrize("n,point", PUBLISHED_POINTS)
def test_the_compiled_step_reproduces_the_golden_delta_c_words(n, point):
    """tests/golden/fixed_law_delta_c.npz (the reference's words) through the compiled step."""
    assert GOLD is not None and int(GOLD["word_bits"]) == 32
    case = get_case(n)
    table = fsw_table(case, case.point(point).params, case_plant(case, default_vehicle()))
    r = qz.replay(table, T, qz.canned_inputs(T), 32, compiled=True)
    lsb = law_fixed.formats(32)["command"].lsb
    raw = np.rint(r.delta_c[:, 0] / lsb).astype(np.int64)
    assert np.array_equal(raw * lsb, r.delta_c[:, 0])
    assert np.array_equal(raw, GOLD[f"case{n}_{point}_delta_c"])
    assert [r.saturations[s] for s in law_fixed.SATURATION_SIGNALS] == GOLD[f"case{n}_{point}_saturations"].tolist()
    ref = qz.replay(table, T, qz.canned_inputs(T), 32)
    assert ref.rate_acc_max == r.rate_acc_max and ref.saturations == r.saturations


# ------------------------------------------------------------------------ random input sequences

_SPECIAL = (np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, -0.0)


def _random_inputs(rng: np.random.Generator, n: int, word_bits: int, batch: int | None):
    """n cycles of inputs: mostly within the wire ranges, with bursts beyond them, specials and exact
    rounding ties (k + ½)·LSB of each input's format."""
    q = law_fixed.formats(word_bits)
    scales = (("angle", 0.05, 1.5), ("dv", 0.5, 20.0), ("delta", 0.01, 0.2))
    shape = () if batch is None else (batch,)
    out = []
    for _ in range(n):
        cyc = []
        for name, typical, big in scales:
            kind = rng.integers(0, 10)
            if kind < 6:
                v = rng.normal(0.0, typical, shape)
            elif kind < 8:
                v = rng.uniform(-big, big, shape)
            elif kind < 9:
                v = (rng.integers(-1000, 1000, shape) + 0.5) * q[name].lsb
            else:
                v = np.asarray(rng.choice(_SPECIAL, shape))
            cyc.append(np.asarray(v, dtype=float) if batch is not None else float(v))
        out.append(tuple(cyc))
    return out


def _perturbed_tables(vehicle, n: int, count: int, rng: np.random.Generator, sigma: float = 0.3):
    case = get_case(n)
    pm, _ = point_table(vehicle, n, "initial")
    base = dict(case.point("initial").params)
    tables = []
    while len(tables) < count:
        d = {k: (v * float(np.exp(rng.normal(0.0, sigma))) if k in case.free_names else v) for k, v in base.items()}
        try:
            tables.append(fsw_table(case, d, pm))
        except ValueError:  # outside a declared range: draw again
            continue
    return tables


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), word_bits=st.integers(law_fixed.MIN_WORD_BITS, law_fixed.MAX_WORD_BITS),
       case_n=st.sampled_from([1, 3, 4]))
def test_random_sequences_at_every_word_length_bit_for_bit(vehicle, seed, word_bits, case_n):
    rng = np.random.default_rng(seed)
    table = _perturbed_tables(vehicle, case_n, 1, rng)[0]
    try:
        law_fixed.design(table, T, word_bits)
    except ParamError:  # a table a short word cannot hold: the compiled design refuses it the same way
        with pytest.raises(ParamError, match="does not fit"):
            K.design(table, T, word_bits)
        return
    _lockstep(table, _random_inputs(rng, 120, word_bits, None), word_bits)


@pytest.mark.parametrize("word_bits", [32, 20])
def test_a_batch_with_per_member_inputs_is_bit_for_bit(vehicle, word_bits):
    rng = np.random.default_rng(word_bits)
    tables = _perturbed_tables(vehicle, 3, 5, rng)
    _lockstep(tables, _random_inputs(rng, 200, word_bits, len(tables)), word_bits)
    # scalar inputs are broadcast to every member, as the reference does
    _lockstep(tables, _random_inputs(rng, 50, word_bits, None), word_bits)


@pytest.mark.parametrize("order", [1.0, 4.0])
def test_both_filter_orders_are_bit_for_bit(order):
    table = default_table().replace(filter_order=order)
    rng = np.random.default_rng(int(order))
    _lockstep(table, _random_inputs(rng, 300, 32, None))


# ------------------------------------------------------------------------ packing


@pytest.mark.parametrize("word_bits", [32, 16])
def test_pack_fixed_tables_is_bit_equal_to_the_reference_design(vehicle, word_bits):
    rng = np.random.default_rng(word_bits)
    tables = _perturbed_tables(vehicle, 1, 100, rng, sigma=0.5)
    tables = [t.replace(filter_unit_dc=0.0) if i % 3 == 0 else t for i, t in enumerate(tables)]
    ref = lk.pack_fixed(law_fixed.design(tables, T, word_bits))
    c, got = lk.pack_fixed_tables(tables, T, word_bits)
    for name, a, b in zip(ref._fields, ref, got):
        assert _same(a, b), name
    assert _same(K.design(tables, T, word_bits).pack.scal, got.scal)
    for name in ("k_f", "lr_sos", "bend_sos", "inv_t", "mag_limit"):
        assert _same(getattr(c, name), getattr(law_fixed.design(tables, T, word_bits), name)), name


def test_a_table_that_does_not_fit_is_refused_by_the_compiled_design_too():
    bad = default_table().replace(filter_order=1.0, zero=1e-4, pole1=5.0, filter_unit_dc=1.0)
    for design in (lambda: K.design(bad, T), lambda: lk.pack_fixed_tables([bad], T)):
        with pytest.raises(ParamError, match="does not fit"):
            design()


# ------------------------------------------------------------------------ the compiled transient


def _bus_twin(monkeypatch, pm, table, cfg, record=False):
    """The numpy reference ``simulate`` (numpy law_fixed.step), flying the plant process's compiled
    cycle instead of the numpy one: the computation the lockstep bus does."""
    with monkeypatch.context() as m:
        m.setattr(tr, "PlantCycle", CompiledCycle)
        return simulate(pm, table, cfg, record=record)


FIXED_CFGS = {"noise": TransientConfig(backend="fixed"), "clean": TransientConfig(backend="fixed", noise=False),
              "wire": TransientConfig(backend="fixed", wire=True),
              "w16": TransientConfig(backend="fixed", word_bits=16)}


@pytest.mark.parametrize("cfg", list(FIXED_CFGS.values()), ids=list(FIXED_CFGS))
@pytest.mark.parametrize("n,point", PUBLISHED_POINTS)
def test_compiled_fixed_transient_is_the_reference_loop_bit_for_bit(monkeypatch, vehicle, n, point, cfg):
    pm, table = point_table(vehicle, n, point)
    got = simulate_compiled(pm, table, cfg)
    twin = _bus_twin(monkeypatch, pm, table, cfg)
    assert got.max_alpha_deg.tobytes() == twin.max_alpha_deg.tobytes()
    assert not got.diverged[0]
    # against the numpy plant cycle: its BLAS mode sums need not round as the kernel's on every CPU, and
    # a rounding difference can move one accelerometer pulse (docs/kernel.md): close, not equal
    ref = simulate(pm, table, cfg)
    assert np.max(np.abs(got.max_alpha_deg / ref.max_alpha_deg - 1.0)) <= NUMPY_PLANT_REL


def test_compiled_fixed_transient_records_the_reference_histories(monkeypatch, vehicle):
    pm, table = point_table(vehicle, 4, "final")
    cfg = FIXED_CFGS["wire"]
    got = simulate_compiled(pm, table, cfg, record=True)
    twin = _bus_twin(monkeypatch, pm, table, cfg, record=True)
    assert np.array_equal(got.t, twin.t) and set(got.history) == set(HISTORY_SIGNALS)
    for k in HISTORY_SIGNALS:
        assert _same(got.history[k], twin.history[k]), k
    # the fixed law, not the float64 one
    flt = simulate_compiled(pm, table, TransientConfig(wire=True), record=True)
    assert not np.array_equal(flt.history["delta_c"], got.history["delta_c"])


@pytest.mark.parametrize("cfg", [FIXED_CFGS["noise"], FIXED_CFGS["wire"]], ids=["noise", "wire"])
def test_fixed_lockstep_blocks_equal_member_by_member_runs(vehicle, cfg):
    rng = np.random.default_rng(7)
    pm, _ = point_table(vehicle, 3, "initial")
    tables = _perturbed_tables(vehicle, 3, 68, rng, sigma=0.4)
    tables += [point_table(vehicle, 3, "initial", k_f=0.3)[1], point_table(vehicle, 3, "initial", k_f=9.0)[1]]
    one = simulate_compiled(pm, tables, cfg, block=1)
    blocks = simulate_compiled(pm, tables, cfg)
    assert one.diverged[-2:].all() and 2 <= one.diverged.sum() < len(tables)
    assert np.array_equal(one.diverged, blocks.diverged)
    assert one.max_alpha_deg.tobytes() == blocks.max_alpha_deg.tobytes()
    singles = np.array([simulate_compiled(pm, t, cfg).max_alpha_deg[0] for t in tables[:4] + tables[-2:]])
    assert singles.tobytes() == np.concatenate([one.max_alpha_deg[:4], one.max_alpha_deg[-2:]]).tobytes()


def test_a_diverging_fixed_run_stops_where_the_reference_stops(monkeypatch, vehicle):
    pm, table = point_table(vehicle, 3, "initial", k_f=0.3)
    cfg = TransientConfig(backend="fixed", noise=False)
    got = simulate_compiled(pm, table, cfg, record=True)
    twin = _bus_twin(monkeypatch, pm, table, cfg, record=True)
    assert got.diverged[0] and twin.diverged[0] and np.isinf(got.max_alpha_deg[0])
    for k in HISTORY_SIGNALS:
        assert _same(got.history[k], twin.history[k]), k


def test_the_evaluator_runs_the_compiled_fixed_transient(monkeypatch, vehicle):
    case = get_case(2)
    ev = InProcessEvaluator(case, vehicle, FIXED_CFGS["wire"])
    table = ev.table(case.point("final").params)
    calls = []
    real = simulate_compiled

    def spy(*a, **kw):
        calls.append(a[2].backend)
        return real(*a, **kw)

    monkeypatch.setattr("acldt_opt.analysis.evaluator.simulate_compiled", spy)
    got = ev.transients([table])
    assert calls == ["fixed"]
    assert got.max_alpha_deg.tobytes() == _bus_twin(monkeypatch, ev.pm, table, ev.cfg).max_alpha_deg.tobytes()
    numpy_ev = InProcessEvaluator(case, vehicle, FIXED_CFGS["wire"], transient_model="numpy")
    assert abs(numpy_ev.transients([table]).max_alpha_deg[0] / got.max_alpha_deg[0] - 1) <= NUMPY_PLANT_REL


# ------------------------------------------------------------------------ the flight-software process


def test_the_flight_software_steps_the_compiled_fixed_law_unless_told_otherwise():
    from flight_sw.config import FswConfig
    from flight_sw.node import FswNode

    class NoBus:
        def send(self, msg, timeout=None):
            pass

    key = b"k" * 32
    assert FswNode(NoBus(), FswConfig(key=key)).law is K  # the default backend, fixed
    assert FswNode(NoBus(), FswConfig(key=key, numpy_law=True)).law is law_fixed
    assert FswNode(NoBus(), FswConfig(key=key, backend="float64")).law is law


def test_a_fresh_process_loads_the_compiled_step_from_the_cache():
    """First call in a new process: the machine code is loaded from numba's on-disk cache, not compiled
    (docs/kernel.md; the first-call latency is in docs/timing.md)."""
    code = ("from flight_sw.backends import get_compiled_backend; from flight_sw import kernel; "
            "get_compiled_backend('fixed'); s = kernel.fixed_law_batch.stats; "
            "print(sum(s.cache_hits.values()), sum(s.cache_misses.values()))")
    get_compiled_backend("fixed")  # compiled (and cached) here if it was not yet
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True)
    hits, misses = (int(x) for x in out.stdout.strip().splitlines()[-1].split())
    assert hits >= 1 and misses == 0, out.stdout
