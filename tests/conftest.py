"""Shared fixtures: the default vehicle, plant models of both flight conditions, the cases."""

from __future__ import annotations

import os
import signal

import pytest

from acldt_opt.analysis.cases import CASE_NUMBERS, case_plant, fsw_table, get_case
from bus_defs import dbc
from plant_sim.vehicle import default_vehicle, plant_model

#: every 10 ms frame of a run (FSW_TLM_MEAS is sent only in a loop-measurement run: docs/measure.md)
CYCLIC_10MS = [n for n in dbc.frame_names() if dbc.cycle_time(n) == 0.010 and n != "FSW_TLM_MEAS"]
PUBLISHED_POINTS = [(n, p) for n in CASE_NUMBERS for p in ("initial", "final") if p in get_case(n).points]


#: the markers that take a test out of the fast tier (pyproject.toml defines them; docs/testing.md)
NOT_FAST = ("vcan", "realtime", "campaign", "slow", "optin")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tiers by construction: a test with none of :data:`NOT_FAST` is ``fast`` (so ``-m fast``
    is the inner loop and nothing slow can slip into it unmarked: tests/test_structure.py times the
    tier's budget per test); an ``optin`` test runs only when the ``-m`` expression names ``optin``
    (the long campaigns that replaced the ACLDT_SLOW / ACLDT_MEASURE_FULL environment switches)."""
    wants_optin = "optin" in (config.getoption("markexpr") or "")
    for item in items:
        names = {m.name for m in item.iter_markers()}
        if not names & set(NOT_FAST):
            item.add_marker(pytest.mark.fast)
        if "optin" in names and not wants_optin:
            item.add_marker(pytest.mark.skip(reason="opt-in campaign: run with -m optin (docs/testing.md)"))


@pytest.fixture(scope="session")
def vehicle():
    return default_vehicle()


@pytest.fixture(scope="session")
def pm_nominal(vehicle):
    return plant_model(vehicle, "q4670")


def point_table(vehicle, n: int, point: str, **changes: float):
    """(plant model, flight-software table) of a published point, with design changes applied."""
    case = get_case(n)
    pm = case_plant(case, vehicle)
    design = dict(case.point(point).params)
    design.update(changes)
    return pm, fsw_table(case, design, pm)


@pytest.fixture(scope="session", autouse=True)
def bench_key_for_tests(tmp_path_factory):
    """Every test (and every process it starts) uses a key and a counter file of its own session,
    never the checkout's .acldt/ or the user's (README, "State"; docs/security.md)."""
    from flight_sw.freshness import ENV_STATE_FILE
    from flight_sw.upload import ENV_KEY_FILE, init_key

    where = tmp_path_factory.mktemp("bench-security")
    init_key(where / "bench.key")
    saved = {k: os.environ.get(k) for k in (ENV_KEY_FILE, ENV_STATE_FILE, "ACLDT_PLANT_STATE")}
    os.environ[ENV_KEY_FILE] = str(where / "bench.key")
    os.environ[ENV_STATE_FILE] = str(where / "fsw_counters.json")
    os.environ["ACLDT_PLANT_STATE"] = str(where / "plant_freshness.json")
    yield where / "bench.key"
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session", autouse=True)
def private_bench_folder(tmp_path_factory):
    """Tests never attach to the user's persistent vcan bench (``acldt vcan up``) and never leave one
    where a user's commands would attach to it: benches of this session live in a folder of its own
    (docs/vcan.md, "The persistent bench")."""
    saved = os.environ.get("BUS_DEFS_BENCH_DIR")
    os.environ["BUS_DEFS_BENCH_DIR"] = str(tmp_path_factory.mktemp("benches"))
    yield os.environ["BUS_DEFS_BENCH_DIR"]
    if saved is None:
        os.environ.pop("BUS_DEFS_BENCH_DIR", None)
    else:
        os.environ["BUS_DEFS_BENCH_DIR"] = saved


def default_sigint() -> None:
    """``preexec_fn`` of a child a test will Ctrl-C: SIGINT's default action, whatever the suite
    inherited (a shell's background job starts with SIGINT ignored, and an ignored signal stays
    ignored across exec: Python then never raises KeyboardInterrupt)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture
def buses():
    """A factory of python-can ``virtual`` buses on one private channel, each node its own (the fast
    node tests' bus: the in-process benches of test_sil_nodes, test_attacks, test_ports, …); all shut
    down after the test."""
    import uuid

    from bus_defs.config import BusConfig, open_bus

    channel = BusConfig(interface="virtual", channel=f"test-{uuid.uuid4().hex}")
    opened = []

    def factory():
        opened.append(open_bus(channel))
        return opened[-1]

    yield factory
    for bus in opened:
        bus.shutdown()
