"""A real-time bench watched live from a browser (docs/rerun.md REC-14): ``acldt sil --mode realtime --serve``
from the host, the bench in a User-Mode Linux guest (no network inside) forwarding its frames through a
file to the recorder in the host's command, which serves them; a client reads the served stream while
the run goes on (``acldt_opt.bench.recorder_benchmark.served_sil_run``). Against a run without: no more
overruns and late commands.

One pair (without, then watched) to keep CI short. What can fail honestly is the comparison, a statistic
on a shared host: so it comes last, after the recording is checked, with the allowance of
tests/test_record_realtime.py (1 % of the cycles + 2 + a quarter of the count without) and behind the
real-time guard (tests/realtime_guard.py: a run whose timing did not hold cannot tell what watching
costs; a skip by default, a failure under ``ACLDT_REALTIME_STRICT=1``). ``python -m
acldt_opt.bench.recorder_benchmark --live --pairs N`` measures more pairs.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from acldt_opt.bus_host import uml, vcan

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.vcan, pytest.mark.realtime, pytest.mark.slow,
              pytest.mark.skipif(not (vcan.native_vcan_available() or uml.uml_available()),
                                 reason="neither native vcan nor user-mode-linux here")]
pytest.importorskip("rerun")
pytest.importorskip("datafusion")
from realtime_guard import check_real_time_held  # noqa: E402
from rrd_readback import series, store  # noqa: E402

from acldt_opt.bench.recorder_benchmark import SIL_REALTIME, served_sil_run  # noqa: E402


def test_a_real_time_run_watched_live_has_no_more_overruns_than_one_without(tmp_path: Path) -> None:
    without = subprocess.run([sys.executable, "-m", "acldt_opt.cli", *SIL_REALTIME], cwd=ROOT, capture_output=True,
                             text=True, timeout=900)
    assert without.stdout, without.stderr[-2000:]
    r0 = json.loads(without.stdout)
    r1 = served_sil_run(tmp_path, ["--rrd", str(tmp_path / "served.rrd")])
    host = r1["host_recording"]
    assert r1.get("valid") is not None and host is not None and r1["page_status"] == 200, r1["host_lines"][-20:]
    assert r1["client_exit"] == 0
    # in the guest a tap only forwarded (no Rerun stream there); every frame came to the host while the bench ran
    assert r1["recording"]["forwarded"] == host["frames"], (r1["recording"], host)
    assert host["live"] >= 0.9 * host["frames"] and host["lag_p50_s"] < 2.0, host
    # what the client read while it was served holds every TRUTH_1 the tuner saw, on wall_time too
    st = store(tmp_path / "client" / "output.rrd")
    k, _ = series(st, "/bus/TRUTH_1/CYCLE", "cycle")
    n = r1["cycles"]  # (a lean tuner does not hear TRUTH_1)
    assert len(k) >= n > 0, (len(k), n)
    assert len(series(st, "/bus/TRUTH_1/CYCLE", "wall_time")[0]) == len(k)
    assert len(series(st, "/transient/alpha/alpha", "sim_time")[0]) == 500  # the model beside it
    assert len(series(store(tmp_path / "served.rrd"), "/bus/TRUTH_1/CYCLE", "cycle")[0]) == len(k)
    rows = {name: (r["timing"]["overruns"], r["load"]["late_commands"], r["cycles"], r["reason"])
            for name, r in (("without", r0), ("watched", r1))}
    print("\n" + "\n".join(f"{n}: overruns {o}, late {late} of {c}: {why}" for n, (o, late, c, why) in rows.items())
          + f"\nrecorded on the host: {host}")
    for r in (r0, r1):  # overruns compare only over whole runs (a diverged run stops counting early)
        if r["cycles"] != 500:
            pytest.skip(f"host too loaded for real time (a run ended at cycle {r['cycles']}: {r['reason']})")
    for r in (r0, r1):
        check_real_time_held(r)
    for what, count in (("overruns", lambda r: sum(r["timing"]["overruns"].values())),
                        ("late commands", lambda r: r["load"]["late_commands"])):
        allowance = 0.01 * 500 + 2 + 0.25 * count(r0)
        assert count(r1) <= count(r0) + allowance, (what, rows)
