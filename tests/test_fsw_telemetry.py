"""The fixed-point law's saturation counters on the bus (FSW_TLM_5): the pure monitor, the DBC's
names, and the node sending them. Requirements: docs/fsw_process.md (FSWP-11), docs/bus.md."""

from __future__ import annotations

import pytest

from bus_defs import dbc
from flight_sw.law_fixed import SATURATION_SIGNALS
from flight_sw.telemetry import SaturationMonitor, signal_of_first

N = len(SATURATION_SIGNALS)


def _counts(**by_name: int) -> list[int]:
    return [by_name.get(name, 0) for name in SATURATION_SIGNALS]


def test_the_dbc_names_the_saturating_signals_of_the_fixed_law_in_order() -> None:
    choices = dbc.signal("FSW_TLM_5", "SAT_FIRST").choices
    assert [str(choices[k]) for k in sorted(choices)] == ["NONE", *(s.upper() for s in SATURATION_SIGNALS)]
    assert dbc.signal("FSW_TLM_5", "SAT_MASK").length == N
    assert [signal_of_first(i) for i in range(N + 1)] == [None, *SATURATION_SIGNALS]


def test_the_monitor_reports_total_first_mask_and_this_cycle() -> None:
    m = SaturationMonitor()
    assert m.update(_counts()) == {"SAT_TOTAL": 0, "SAT_FIRST": 0, "SAT_MASK": 0, "SAT_CYCLE": 0}
    got = m.update(_counts(rate_low=1, lr_in=2))  # two signals in the same cycle: the upstream one first
    assert got == {"SAT_TOTAL": 3, "SAT_FIRST": 1 + SATURATION_SIGNALS.index("lr_in"),
                   "SAT_MASK": (1 << SATURATION_SIGNALS.index("lr_in")) | (1 << SATURATION_SIGNALS.index("rate_low")),
                   "SAT_CYCLE": 3}
    got = m.update(_counts(rate_low=1, lr_in=2, theta_m=4))  # a later clamp does not change the first
    assert got["SAT_FIRST"] == 1 + SATURATION_SIGNALS.index("lr_in") and got["SAT_CYCLE"] == 4
    assert got["SAT_TOTAL"] == 7 and got["SAT_MASK"] & 1
    m.reset()
    assert m.update(_counts()) == {"SAT_TOTAL": 0, "SAT_FIRST": 0, "SAT_MASK": 0, "SAT_CYCLE": 0}


def test_the_counters_saturate_at_their_field_width_and_encode() -> None:
    m = SaturationMonitor()
    got = m.update([70_000] * N)
    assert got["SAT_TOTAL"] == 65_535 and got["SAT_CYCLE"] == 255 and got["SAT_MASK"] == 2 ** N - 1
    payload = dbc.encode("FSW_TLM_5", {"CYCLE_TAG": 0, **got})  # strict: every field within its range
    assert dbc.decode("FSW_TLM_5", payload)["SAT_TOTAL"] == 65_535


def test_a_law_without_counters_reports_zeros() -> None:
    m = SaturationMonitor()
    assert set(m.update(None).values()) == {0}
    with pytest.raises(ValueError, match="saturation counters"):
        m.update([0, 0])

