"""The bus contract in one namespace: ``from bus_defs import dbc; dbc.encode(...)``.

Other packages never write a frame identifier, bit position or scaling: they name a frame and its
signals (as written in ``boost_sil.dbc``) and call this namespace. It holds no logic of its own; it
re-exports the public names of

* :mod:`bus_defs.database` — the DBC loaded once; frame and signal look-ups, value tables, cycle
  times, counter widths, cycle sets, parameter slots, bus load;
* :mod:`bus_defs.codec` — encode/decode by name with E2E applied, the one rounding rule
  (:func:`wire_value`), :class:`Encoder`, CRC-32 check values;
* :mod:`bus_defs.receive` — :class:`Receiver`, :class:`FaultCounters`, :class:`FrameCheck`,
  :class:`CycleAssembler`, :class:`CheckedPair` (a value frame vouched for by a
  protected one).

Sending::

    tx = Encoder()                        # keeps one E2E counter per frame
    bus.send(tx.message("ACT_CMD", {"FSW_MODE": "RUN", "MAG_LIM": 0, "BUCKET_LIM": 0,
                                    "CYCLE_ECHO": k, "DELTA_C": delta_c}))

Receiving::

    rx = Receiver(node="PLANT")           # checks identifier, length, CRC and counter; counts faults
    got = rx.check(bus.recv())
    if got.accepted and got.name == "ACT_CMD": ...
    sensors = CycleAssembler("SENSORS")   # a cycle's frames, complete
    if (cycle_set := sensors.add(got)) is not None: ...
"""

from __future__ import annotations

from bus_defs import e2e
from bus_defs.codec import (
    DecodeError,
    EncodeError,
    Encoder,
    Value,
    can_message,
    decode,
    encode,
    param_table_crc,
    payload_crc32,
    wire_value,
)
from bus_defs.database import (
    DBC_PATH,
    bus_load,
    counter_modulus,
    cycle_set_frames,
    cycle_time,
    enum_label,
    enum_value,
    frame_id,
    frame_loads,
    frame_name,
    frame_names,
    is_protected,
    load_db,
    message,
    param_signal,
    param_signals,
    signal,
    signal_lsb,
    worst_case_frame_bits,
)
from bus_defs.receive import (
    CheckedPair,
    CycleAssembler,
    CycleSet,
    FaultCounters,
    FrameCheck,
    PairResult,
    Received,
    Receiver,
)

__all__ = [
    "DBC_PATH",
    "CheckedPair",
    "CycleAssembler",
    "CycleSet",
    "DecodeError",
    "EncodeError",
    "Encoder",
    "FaultCounters",
    "FrameCheck",
    "PairResult",
    "Received",
    "Receiver",
    "Value",
    "bus_load",
    "can_message",
    "counter_modulus",
    "cycle_set_frames",
    "cycle_time",
    "decode",
    "e2e",
    "encode",
    "enum_label",
    "enum_value",
    "frame_id",
    "frame_loads",
    "frame_name",
    "frame_names",
    "is_protected",
    "load_db",
    "message",
    "param_signal",
    "param_signals",
    "param_table_crc",
    "payload_crc32",
    "signal",
    "signal_lsb",
    "wire_value",
    "worst_case_frame_bits",
]
