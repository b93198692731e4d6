"""Regenerate tests/golden/fixed_law_delta_c.npz on purpose.

Run after an intended change of the fixed-point law's arithmetic, its Q formats or the canned inputs:

    PYTHONPATH=. .venv/bin/python tools/regen_fixed_golden.py

It records, for the ten published points at the default 32-bit word, the raw δc words (command
format, int64) the fixed-point law gives for the canned sensor sequence
(acldt_opt.analysis.quantisation.canned_inputs: attitude steps into both limiters, a chirp through
the bending filter's band, inputs beyond their ranges) and the saturation counts at the end, which
tests/test_fixed_point.py then holds the law to bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from acldt_opt.analysis.cases import CASE_NUMBERS, case_plant, fsw_table, get_case
from acldt_opt.analysis.quantisation import canned_inputs, replay
from flight_sw import law_fixed
from plant_sim.vehicle import default_vehicle

out = Path(__file__).resolve().parents[1] / "tests" / "golden" / "fixed_law_delta_c.npz"
vehicle = default_vehicle()
T = vehicle.timing.sample_period_s
lsb = law_fixed.formats(law_fixed.DEFAULT_WORD_BITS)["command"].lsb
arrays = {}
for n in CASE_NUMBERS:
    case = get_case(n)
    pm = case_plant(case, vehicle)
    for point in case.points:
        table = fsw_table(case, case.point(point).params, pm)
        r = replay(table, T, canned_inputs(T), law_fixed.DEFAULT_WORD_BITS)
        arrays[f"case{n}_{point}_delta_c"] = np.rint(r.delta_c[:, 0] / lsb).astype(np.int64)
        arrays[f"case{n}_{point}_saturations"] = np.array([r.saturations[s] for s in law_fixed.SATURATION_SIGNALS])
np.savez_compressed(out, word_bits=law_fixed.DEFAULT_WORD_BITS, **arrays)
print(f"wrote {out}")
