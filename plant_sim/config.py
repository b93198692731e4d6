"""The plant process's command line, state file and settings (``python -m plant_sim``); the node is
:mod:`plant_sim.node`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bus_defs import keyring, secoc
from bus_defs import node_runtime as rt
from bus_defs.freshness import state_path

from .vehicle import PlantModel, Vehicle, default_vehicle, load_vehicle, plant_model, with_rk4_step

__all__ = ["default_state_path", "parser", "settings_from_args"]


def parser(prog: str = "python -m plant_sim") -> argparse.ArgumentParser:
    """The process's command line: the bus arguments, ``-v``, the vehicle and the run limits."""
    p = argparse.ArgumentParser(prog=prog, description="The plant process on the CAN bus: vehicle, "
                                "actuator, IMU, wind, RK4; SENSORS and TRUTH every 10 ms; run control.")
    rt.add_node_arguments(p, "log run control", rt_priority=rt.PLANT_RT_PRIORITY)
    p.add_argument("--vehicle", metavar="FILE.toml", help="vehicle file (default: the package's)")
    p.add_argument("--condition", metavar="NAME", help="flight condition of the vehicle, e.g. q4670 "
                   "(default: the vehicle's first)")
    p.add_argument("--rk4-step", type=float, default=None, metavar="S",
                   help="integrate with this RK4 step (seconds) instead of the vehicle file's; it must "
                   "divide the cycle and the computation delay (acldt measure: 0.00125)")
    p.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                   help="lockstep: seconds to wait for the ACT_CMD of a cycle before the run is invalid")
    p.add_argument("--divergence-alpha", type=float, default=1.0, metavar="RAD",
                   help="|alpha| that ends a run as diverged (default 1 rad)")
    g = p.add_argument_group("security (docs/security.md)")
    g.add_argument("--key-file", type=Path, default=None, metavar="FILE",
                   help="the bench's secret key (default: $ACLDT_BENCH_KEY, else bench.key in "
                   "$ACLDT_STATE_DIR or the checkout's .acldt/; `acldt key path` prints it; "
                   "`acldt key rotate` is taken at the next RESET)")
    g.add_argument("--insecure-bench-key", action="store_true",
                   help="accept commands signed with the PUBLISHED default key (tests only)")
    g.add_argument("--state-file", type=Path, default=None, metavar="FILE",
                   help="the last accepted command freshness value (default: $ACLDT_PLANT_STATE, else "
                   "plant_freshness.json in $ACLDT_STATE_DIR or the checkout's .acldt/)")
    return p


def default_state_path() -> Path:
    """``$ACLDT_PLANT_STATE``, else ``plant_freshness.json`` where the state lives (:mod:`bus_defs.state`)."""
    return state_path("plant_freshness.json", "ACLDT_PLANT_STATE")


def settings_from_args(args: argparse.Namespace) -> tuple[PlantModel, dict[str, Any]]:
    """The plant model and the node's keyword arguments of a command line (raises on bad input:
    a vehicle file, a step, a key or a damaged state file)."""
    vehicle: Vehicle = load_vehicle(args.vehicle) if args.vehicle else default_vehicle()
    if args.rk4_step is not None:
        vehicle = with_rk4_step(vehicle, args.rk4_step, "--rk4-step")
    pm = plant_model(vehicle, args.condition or vehicle.conditions[0].name)
    key = keyring.resolve_ring(args.key_file, insecure=args.insecure_bench_key)
    state = args.state_file if args.state_file is not None else default_state_path()
    secoc.LastFreshness(state)  # a damaged file stops the start here, with its message
    return pm, {"lockstep_timeout_s": args.lockstep_timeout, "divergence_alpha_rad": args.divergence_alpha,
                "key": key, "freshness_file": state, "rt_priority": args.rt_priority}
