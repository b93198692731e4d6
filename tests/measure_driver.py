"""Driver for the vcan measurement tests: runs *on the bus* (inside the guest or on a host vcan).

``python tests/measure_driver.py BACKEND OUT.json`` measures the ten published points in lockstep in one
bench (one pair of node processes) and writes each result's JSON (docs/measure.md, MEAS-7)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from acldt_opt.analysis.cases import CASE_NUMBERS, get_case
from acldt_opt.measure.runner import MeasureRun, measure
from bus_defs.config import BusConfig


def main(backend: str, out: Path) -> None:
    points = [(n, p, dict(get_case(n).point(p).params)) for n in CASE_NUMBERS for p in ("initial", "final")
              if p in get_case(n).points]
    run = MeasureRun(bus=BusConfig(channel="vcan0"), backend=backend, node_output=False)
    results = measure(run, points, progress=lambda s: print(s, file=sys.stderr, flush=True))
    out.write_text(json.dumps([r.to_json() for r in results], indent=1))


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]))
