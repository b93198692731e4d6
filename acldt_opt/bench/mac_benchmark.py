"""Benchmark: what authenticating the cyclic data costs a cycle, against encoding the same frames.

``python -m acldt_opt.bench.mac_benchmark [--repeat N] [--json]``

Times, in this one process (so the ratio holds wherever it runs: the host, or the guest with
``acldt vcan shell -- .venv/bin/python -m acldt_opt.bench.mac_benchmark``), the work the authenticated
cycle adds (docs/security.md):

* *sign*: one authenticator MAC over a group (:class:`bus_defs.cycle_auth.CycleSigner`): SENSORS
  (2 frames), ACT (1), TRUTH (9), FSW_TLM (6);
* *verify*: a receiver's candidate bookkeeping and the release of a group (:class:`CycleVerifier`,
  ``frame`` per covered frame then ``auth``), without and with one forged frame first;
* *the baseline*: encoding the same frames (the codec, :func:`bus_defs.dbc.encode`: what the nodes
  already paid for every frame before the MAC).

It prints µs per operation and per cycle for each node (plant: sign TRUTH and SENSORS, verify ACT;
flight software: verify SENSORS, sign FSW_TLM and ACT) and the ratio to encoding the node's frames.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

from bus_defs import dbc
from bus_defs.cycle_auth import CycleSigner, CycleVerifier, covered

_KEY = bytes(range(32))
_GROUPS = ("SENSORS_AUTH", "ACT_AUTH", "TRUTH_AUTH", "FSW_TLM_AUTH")


def _zeros(name: str) -> dict:
    return {s.name: (s.minimum or 0) if s.minimum and s.minimum > 0 else 0
            for s in dbc.message(name).signals if not s.name.startswith("E2E_")}


def _time(fn: Callable[[], object], repeat: int) -> float:
    """Median µs of one call, over 7 batches of ``repeat`` calls."""
    runs = []
    for _ in range(7):
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        runs.append((time.perf_counter() - t0) / repeat * 1e6)
    return statistics.median(runs)


def _verify(verifier: CycleVerifier, names: list[str], payloads: list[bytes], mac: int,
            forged: bytes | None = None) -> None:
    """A receiver's work for one cycle: the candidates (a forged first one), then the release."""
    verifier.start(7)
    if forged is not None:
        verifier.frame(names[0], 3, forged)
    for n, p in zip(names, payloads, strict=True):
        verifier.frame(n, 3, p)
    assert verifier.auth(3, mac) is not None


def measure(repeat: int = 2000) -> dict[str, Any]:
    """The figures (µs) of the module doc."""
    out: dict[str, Any] = {"groups": {}}
    for group in _GROUPS:
        names = [n for n in covered(group) if n != "FSW_TLM_MEAS"]
        payloads = [dbc.encode(n, _zeros(n)) for n in names]
        signer, verifier = CycleSigner(_KEY, group), CycleVerifier(_KEY, group)
        mac = signer.mac(7, 3, payloads)
        forged = payloads[0][:7] + bytes([payloads[0][7] ^ 0x01])  # another content (the verifier sees no CRC)

        args = (verifier, names, payloads, mac)
        out["groups"][group] = {
            "frames": len(names),
            "sign_us": _time(lambda s=signer, p=payloads: s.mac(7, 3, p), repeat),
            "verify_us": _time(lambda a=args: _verify(*a), repeat // 2),
            "verify_forged_first_us": _time(lambda a=args, f=forged: _verify(*a, forged=f), repeat // 2),
            "encode_us": _time(lambda ns=names: [dbc.encode(n, _zeros(n)) for n in ns], repeat // 2),
        }
    g = out["groups"]
    plant = g["TRUTH_AUTH"]["sign_us"] + g["SENSORS_AUTH"]["sign_us"] + g["ACT_AUTH"]["verify_us"]
    fsw = g["SENSORS_AUTH"]["verify_us"] + g["FSW_TLM_AUTH"]["sign_us"] + g["ACT_AUTH"]["sign_us"]
    plant_enc = g["TRUTH_AUTH"]["encode_us"] + g["SENSORS_AUTH"]["encode_us"]
    fsw_enc = g["FSW_TLM_AUTH"]["encode_us"] + g["ACT_AUTH"]["encode_us"]
    out["per_cycle"] = {"plant_us": plant, "fsw_us": fsw, "plant_encode_us": plant_enc, "fsw_encode_us": fsw_enc,
                        "plant_ratio_to_encode": plant / plant_enc, "fsw_ratio_to_encode": fsw / fsw_enc}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m acldt_opt.bench.mac_benchmark", description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=2000, help="calls per timed batch (default 2000)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    if args.repeat < 10:
        ap.error("--repeat must be at least 10")
    out = measure(args.repeat)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print("authenticated cyclic data: µs per operation (median of 7 batches), this process")
    print(f"{'group':<14}{'frames':>7}{'sign':>9}{'verify':>9}{'forged 1st':>12}{'encode':>9}")
    for group, f in out["groups"].items():
        print(f"{group:<14}{f['frames']:>7}{f['sign_us']:>9.2f}{f['verify_us']:>9.2f}"
              f"{f['verify_forged_first_us']:>12.2f}{f['encode_us']:>9.2f}")
    c = out["per_cycle"]
    print(f"per cycle: plant {c['plant_us']:.1f} µs ({c['plant_ratio_to_encode']:.2f}x its frames' encoding, "
          f"{c['plant_encode_us']:.1f} µs); flight software {c['fsw_us']:.1f} µs "
          f"({c['fsw_ratio_to_encode']:.2f}x, {c['fsw_encode_us']:.1f} µs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
