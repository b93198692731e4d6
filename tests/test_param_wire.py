"""The parameter slots of PARAM_SET (bus_defs) against the flight software's table (flight_sw).

bus_defs knows no control law: it names one multiplexed float32 signal per parameter index in the
DBC. This test, which may import both, keeps the two in step: names and order, wire ranges equal to
the declared ranges, units, and one spare slot per index past the table so that every PARAM_SET
decodes (the FSW answers those with BAD_INDEX).
"""

from __future__ import annotations

import struct

import pytest

from bus_defs import dbc
from flight_sw.params import PARAMS


def test_multiplexed_names_follow_the_parameter_table_in_order() -> None:
    names = dbc.param_signals()
    assert names[: len(PARAMS)] == tuple(p.name.upper() for p in PARAMS)
    assert [p.index for p in PARAMS] == list(range(len(PARAMS)))
    spares = names[len(PARAMS) :]
    assert spares == tuple(f"SPARE_{i:02d}" for i in range(len(PARAMS), len(names)))
    mux = dbc.signal("PARAM_SET", "PARAM_INDEX")
    assert mux.is_multiplexer and len(names) == 1 << mux.length, "every index decodes"


@pytest.mark.parametrize("spec", PARAMS, ids=lambda p: p.name)
def test_each_slot_is_a_float32_whose_wire_range_is_the_declared_range(spec) -> None:  # type: ignore[no-untyped-def]
    sig = dbc.signal("PARAM_SET", dbc.param_signal(spec.index))
    assert sig.multiplexer_ids == [spec.index] and sig.multiplexer_signal == "PARAM_INDEX"
    assert sig.is_float and sig.length == 32 and spec.wire == "float32"
    assert (sig.minimum, sig.maximum) == (spec.lo, spec.hi), "the DBC range is the declared range"
    assert (sig.unit or "") == ("" if spec.unit == "-" else spec.unit)
    for value in (spec.lo, spec.default, spec.hi):
        payload = dbc.encode("PARAM_SET", {"PARAM_TXN": 1, "PARAM_INDEX": spec.index, sig.name: value})
        assert payload[4:8] == struct.pack("<f", value)
        assert dbc.decode("PARAM_SET", payload)[sig.name] == struct.unpack("<f", struct.pack("<f", value))[0]
