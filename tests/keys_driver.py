"""Test driver of the key-rotation vcan test: runs *on the bus* (inside the guest or on a host vcan).

``python tests/keys_driver.py KEY_FILE SYNC_DIR OUT.json``: the plant and flight-software processes
with ``--key-file KEY_FILE`` as ``acldt sil`` starts them, and a tuner on the key ring; one run, then
``SYNC_DIR/ready`` and a wait for ``SYNC_DIR/rotated`` (the test rotates the key *on the host* in
between), then an upload, a RESET, a run and a commit with the old key. OUT.json holds what it saw,
never a key. The nodes' output goes to this process's stdout and stderr.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from acldt_opt.analysis.cases import case_plant, fsw_table, get_case
from acldt_opt.bench.launcher import processes
from acldt_opt.bench.sil import node_commands
from acldt_opt.bench.tuner import SilError, TunerClient
from bus_defs import secoc
from bus_defs.config import BusConfig, open_bus
from bus_defs.keyring import KeyRing
from flight_sw.params import PARAMS
from plant_sim.vehicle import default_vehicle


def main(key_file: Path, sync: Path, out: Path) -> None:
    bus_cfg = BusConfig(channel="vcan0")
    vehicle = default_vehicle()
    case = get_case(4)
    pm = case_plant(case, vehicle)
    table = fsw_table(case, case.point("final").params, pm)
    seen: dict = {}
    # the plant's freshness file of this bench, beside the flight software's (both start from zero: a
    # plant file another test of the session moved on would refuse this bench's commands)
    os.environ["ACLDT_PLANT_STATE"] = str(sync / "plant.json")
    bus, other = open_bus(bus_cfg), None
    try:
        with processes(node_commands(bus_cfg, vehicle, pm, key_file=key_file, state_file=sync / "fsw.json",
                                     stdout=sys.stdout)):
            tuner = TunerClient(bus, key=KeyRing(key_file))
            tuner.wait_nodes()
            crc = tuner.upload(table)
            tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
            seen["run_before"] = tuner.run(mode="lockstep", table_crc=crc).valid
            tuner.sim_ctrl("STOP")
            old = tuner.key
            (sync / "ready").write_text("")
            deadline = time.monotonic() + 300
            while not (sync / "rotated").exists():
                if time.monotonic() > deadline:
                    raise SystemExit("the host never rotated the key")
                time.sleep(0.05)
            seen["upload_before_reset"] = tuner.upload(table) == crc  # the old key until the RESET
            seen["tuner_still_old"] = tuner.key == old
            tuner.reset(case=4, point="final", mode="lockstep", noise=True, seed=1)
            seen["tuner_took_the_newest"] = tuner.key != old and tuner.key == secoc.load_key(key_file)
            result = tuner.run(mode="lockstep", table_crc=crc)  # the plant's result MAC under the new key
            seen["run_after"] = result.valid and result.cycles == 500
            tuner.sim_ctrl("STOP")
            seen["upload_after"] = tuner.upload(table) == crc  # the FSW checks commits with the new key
            other = open_bus(bus_cfg)  # now: it must not hold the earlier PARAM_ACKs
            stale = TunerClient(other, key=old)
            stale.tx = tuner.tx
            stale.fsw_freshness, stale._sent_freshness = tuner.fsw_freshness, tuner._sent_freshness + 10
            stale.new_transaction()
            values = [getattr(table, p.name) for p in PARAMS]
            for p, v in zip(PARAMS, values, strict=True):
                stale.set_param(p.index, v)
            try:
                seen["old_key_commit"] = stale.commit(values, timeout=3.0)[0]
            except SilError as exc:  # the answer is authenticated with the new key: nothing the old key can read
                unread = "no authenticated PARAM_ACK" in str(exc)
                seen["old_key_commit"] = "no authenticated answer" if unread else str(exc)
    finally:
        bus.shutdown()
        if other is not None:
            other.shutdown()
    out.write_text(json.dumps(seen))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]))
