"""Back-to-back runs collected as one (``acldt sil --repeat N``, docs/timing.md TIME-3): the pure
merge, and two lockstep runs over python-can's ``virtual`` bus, each bit-exact."""

from __future__ import annotations

import threading
import uuid

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.analysis.kernel_transient import simulate_compiled
from acldt_opt.analysis.transient import TransientConfig
from acldt_opt.bench.sil import SilRun, repeated_runs
from acldt_opt.bench.tuner import SilResult, TunerClient, merge_runs
from bus_defs.config import BusConfig, open_bus
from flight_sw.node import FswConfig, FswNode
from plant_sim.node import PlantNode
from plant_sim.vehicle import default_vehicle


def _result(alpha: float, jitter: list[float], fsw_overruns: int, *, valid: bool = True) -> SilResult:
    return SilResult(valid=valid, reason="completed" if valid else "plant reports the run invalid (TIMEOUT)",
                     max_alpha_rad=alpha, cycles=500, table_crc=1, mode="realtime", frame_counts={"ACT_CMD": 500},
                     samples={"exec": [100.0] * 3, "latency": [300.0] * 3, "jitter": jitter},
                     overruns={"fsw": fsw_overruns, "plant": 0}, wall_s=5.0)


def test_merged_runs_pool_the_samples_and_sum_cycles_and_overruns() -> None:
    a, b = _result(0.01, [10.0, -20.0], 1), _result(0.02, [30.0], 2)
    m = merge_runs([a, b])
    assert m.valid and m.cycles == 1000 and m.max_alpha_rad == 0.02 and m.wall_s == 10.0
    assert m.overruns == {"fsw": 3, "plant": 0} and m.timing["overruns"] == {"fsw": 3, "plant": 0}
    assert m.timing["abs_jitter_us"]["n"] == 3 and m.timing["abs_jitter_us"]["max"] == 30.0
    assert m.timing["period_us"]["p50"] == 10_010.0
    assert m.frame_counts == {"ACT_CMD": 1000}
    assert [r["max_alpha_deg_hex"] for r in m.runs] == [a.max_alpha_deg_hex(), b.max_alpha_deg_hex()]
    assert merge_runs([a]) is a  # one run is itself, without a "runs" list
    assert "runs" not in a.to_json() and len(m.to_json()["runs"]) == 2


def test_one_invalid_run_makes_the_merged_result_invalid_with_its_reason() -> None:
    m = merge_runs([_result(0.01, [], 0), _result(0.01, [], 0, valid=False)])
    assert not m.valid and "TIMEOUT" in m.reason


KEY = bytes(range(100, 132))  # the test's own bench key (the public one is refused: docs/security.md)


def test_two_back_to_back_lockstep_runs_are_each_bit_exact() -> None:
    backend = "fixed"  # the process's default law
    case = get_case(4)
    pm = case_plant(case, default_vehicle())
    table = fsw_table(case, case.point("final").params, pm)
    cfg = BusConfig(interface="virtual", channel=f"rep-{uuid.uuid4().hex}")
    buses = [open_bus(cfg) for _ in range(3)]
    stop = threading.Event()
    nodes = [PlantNode(buses[0], pm, key=KEY), FswNode(buses[1], FswConfig(key=KEY, backend=backend))]
    threads = [threading.Thread(target=n.run, args=(stop,), daemon=True) for n in nodes]
    for t in threads:
        t.start()
    try:
        tuner = TunerClient(buses[2], key=KEY)
        tuner.wait_nodes(10)
        crc = tuner.upload(table)
        run = SilRun(case=4, point="final", design={}, bus=cfg, repeat=2, backend=backend)
        result = repeated_runs(tuner, run, crc, lambda _: None)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        for b in buses:
            b.shutdown()
    ref = float.hex(float(simulate_compiled(pm, table, TransientConfig(wire=True, backend=backend)).max_alpha_deg[0]))
    assert result.valid and result.cycles == 1000 and len(result.runs) == 2
    assert [r["max_alpha_deg_hex"] for r in result.runs] == [ref, ref]
    assert result.frame_counts["ACT_CMD"] == 1000
