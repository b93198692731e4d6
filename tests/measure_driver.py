"""Driver for the vcan measurement tests.

``python tests/measure_driver.py BACKEND OUT.json`` runs *on the bus* (inside the guest or on a host
vcan): it measures the ten published points in lockstep in one bench (one pair of node processes) and
writes each result's JSON (docs/measure.md, MEAS-7). On the host, :func:`measure_on_bus` runs
``acldt measure`` commands of case 4 final in one guest and reads their JSON back, and :func:`twin` is
the in-process twin of such a run (tests/test_measure_vcan.py, tests/test_measure_realtime_vcan.py).
"""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from acldt_opt.analysis.cases import CASE_NUMBERS, get_case
from acldt_opt.bus_host.vcan import run_on_vcan
from acldt_opt.measure.runner import MeasureRun, measure, measure_in_process
from bus_defs.config import BusConfig

ROOT = Path(__file__).resolve().parent.parent
#: 800 cycles: enough for the crossings, not for GMB (docs/measure.md); the same plan in process
SHORT = ("--settle", "3", "--window", "5")
SHORT_PLAN = {"settle_s": 3.0, "window_s": 5.0}
CASE_4_FINAL = ("measure", "--case", "4", "--point", "final", "--json", "--quiet")


def measure_on_bus(out_dir: Path, jobs: Mapping[str, Sequence[str]], realtime: bool = False) -> dict[str, dict]:
    """Each job's ``acldt`` arguments run one after the other in one guest (``realtime``: a guest for
    real-time runs); name → its JSON, or ``{"error": <the end of its stderr>}`` when it printed none."""
    def acldt(args: Sequence[str]) -> str:
        return " ".join(shlex.quote(a) for a in (sys.executable, "-m", "acldt_opt.cli", *args))

    cmd = "; ".join(f"{acldt(args)} > {out_dir / name}.json 2> {out_dir / name}.err" for name, args in jobs.items())
    run_on_vcan(["sh", "-c", cmd], cwd=ROOT, timeout=1500, realtime=realtime)
    out = {}
    for name in jobs:
        text = (out_dir / f"{name}.json").read_text()
        out[name] = json.loads(text) if text.strip() else {"error": (out_dir / f"{name}.err").read_text()[-2000:]}
    return out


def twin(backend: str, short: bool = False) -> dict[str, float]:
    """The measured margins of case 4 final's in-process twin (the default plan, or ``short``'s)."""
    (run,) = measure_in_process([(4, "final", dict(get_case(4).point("final").params))], backend=backend,
                                plan_options=SHORT_PLAN if short else {})
    return run.measured.as_dict()


def main(backend: str, out: Path) -> None:
    points = [(n, p, dict(get_case(n).point(p).params)) for n in CASE_NUMBERS for p in ("initial", "final")
              if p in get_case(n).points]
    run = MeasureRun(bus=BusConfig(channel="vcan0"), backend=backend, node_output=False)
    results = measure(run, points, progress=lambda s: print(s, file=sys.stderr, flush=True))
    out.write_text(json.dumps([r.to_json() for r in results], indent=1))


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]))
