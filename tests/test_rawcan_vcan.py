"""The fast path on real SocketCAN (docs/bus.md, BUS-19): ``bus_defs.rawcan.FrameIO`` on a python-can
socketcan bus in the guest — a batch of frames leaves in one ``sendmmsg``, in order, and reaches a
python-can receiver bit for bit; kernel filters hold; short and long receive timeouts end on time;
kernel timestamps when asked for."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from acldt_opt.bus_host import uml, vcan
from acldt_opt.bus_host.vcan import run_on_vcan

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(not (vcan.native_vcan_available() or uml.uml_available()),
                                                   reason="neither native vcan nor user-mode-linux here")]

PROBE = r'''
import json, sys, time
import can
from bus_defs import rawcan
tx = can.Bus(interface="socketcan", channel="vcan0")
rx = can.Bus(interface="socketcan", channel="vcan0", can_filters=rawcan.exact_filters([0x20, 0x21, 0x110]))
io, rio = rawcan.FrameIO(tx), rawcan.FrameIO(rx, timestamps=True)
frames = [(0x110 if i % 3 else 0x20, bytes([i] * 8)) for i in range(40)] + [(0x7FF, bytes(8)), (0x21, b"\x01" * 8)]
with io.batch():
    for fid, data in frames:
        io.send(fid, data)
got = []
while (m := rx.recv(0.5)) is not None:
    got.append([m.arbitration_id, bytes(m.data).hex()])
out = {"multi": io._multi is not None, "sent": [[f, d.hex()] for f, d in frames if f != 0x7FF], "got": got}
io.send(0x21, b"\x02" * 8)
f = rio.recv(0.2)
out["one"] = [f.arbitration_id, f.data.hex(), abs(time.time() - f.timestamp) < 5.0]
for wait in (0.01, 0.12):
    t0 = time.monotonic(); none = rio.recv(wait); out[f"wait_{wait}"] = [none is None, time.monotonic() - t0]
print(json.dumps(out))
tx.shutdown(); rx.shutdown()
'''


def test_a_batch_goes_out_in_order_through_the_kernel_filters_and_timeouts_hold(tmp_path: Path) -> None:
    out = tmp_path / "probe.json"
    rc = run_on_vcan(["sh", "-c", f"{sys.executable} -c '{PROBE}' > {out}"], cwd=ROOT, timeout=300)
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["multi"], "sendmmsg is there on Linux"
    assert r["got"] == r["sent"]  # all 41 wanted frames, in order, bit for bit; 0x7FF filtered out
    assert r["one"] == [0x21, "02" * 8, True]
    assert r["wait_0.01"][0] and 0.009 <= r["wait_0.01"][1] < 0.1  # select: precise
    assert r["wait_0.12"][0] and 0.119 <= r["wait_0.12"][1] < 0.5  # SO_RCVTIMEO: jiffies, a bit late at most
