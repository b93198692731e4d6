"""The plant process's command line, state file and settings (``python -m plant_sim``); the node is
:mod:`plant_sim.node`."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus_defs import keyring, secoc
from bus_defs import node_runtime as rt
from bus_defs.freshness import state_path

from .kernel import CompiledCycle
from .schema import DataError, parse_toml
from .vehicle import (
    PlantModel,
    Vehicle,
    default_vehicle,
    load_vehicle,
    plant_model,
    vehicle_from_dict,
    vehicle_text,
    with_rk4_step,
)
from .wind import RampWind

__all__ = ["VehicleSlot", "default_state_path", "parser", "settings_from_args"]


def parser(prog: str = "python -m plant_sim") -> argparse.ArgumentParser:
    """The process's command line: the bus arguments, ``-v``, the vehicle and the run limits."""
    p = argparse.ArgumentParser(prog=prog, description="The plant process on the CAN bus: vehicle, "
                                "actuator, IMU, wind, RK4; SENSORS and TRUTH every 10 ms; run control.")
    rt.add_node_arguments(p, "log run control", rt_priority=rt.PLANT_RT_PRIORITY)
    p.add_argument("--vehicle", metavar="FILE.toml", help="vehicle file (default: the package's)")
    p.add_argument("--condition", metavar="NAME", help="flight condition of the vehicle, e.g. q4670 "
                   "(default: the vehicle's first)")
    p.add_argument("--vehicle-slot", type=Path, default=None, metavar="FILE.json",
                   help='the vehicle a bench hands over between runs: {"vehicle": FILE.toml, "condition": NAME}, '
                   "read at every RESET (written whole and renamed into place); the run's result names what flew "
                   "(docs/plant_process.md PLANT-14)")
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
    slot = None if args.vehicle_slot is None else VehicleSlot(args.vehicle_slot, args.rk4_step)
    return pm, {"lockstep_timeout_s": args.lockstep_timeout, "divergence_alpha_rad": args.divergence_alpha,
                "key": key, "freshness_file": state, "rt_priority": args.rt_priority, "vehicle_slot": slot}


@dataclass
class VehicleSlot:
    """The vehicle a bench hands the plant between runs, without starting the process again (a Monte
    Carlo draw's dispersed vehicle: docs/scaling.md). ``path`` holds ``{"vehicle": FILE.toml,
    "condition": NAME}`` (``null``: the package's vehicle); the plant reads it and the vehicle file at
    every RESET and flies what they say from that RESET on (with ``rk4_step``, the process's
    ``--rk4-step``, if given). The bench learns what flew from the run's authenticated result
    (PLANT_REPORT_2.VEHICLE_CRC), never from the slot: a slot read late or not at all cannot pass for
    the vehicle handed over."""

    path: Path
    rk4_step: float | None = None
    _taken: tuple[bytes, str] | None = field(default=None, repr=False)

    def take(self) -> PlantModel | None:
        """The plant model the slot names now, or None when it names what was taken last (or there is
        no slot file yet). Raises :class:`DataError` naming the slot on one that cannot be flown."""
        try:
            slot = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise DataError(f"vehicle slot {self.path}: {exc.strerror}") from exc
        try:
            doc = json.loads(slot)
            named, condition = doc["vehicle"], str(doc["condition"])
            vehicle_path = None if named is None else Path(str(named))
        except (ValueError, KeyError, TypeError) as exc:
            raise DataError(f'vehicle slot {self.path}: not {{"vehicle": FILE.toml or null, "condition": NAME}} '
                            f"({exc!r})") from exc
        try:
            text, source = vehicle_text(vehicle_path)
        except DataError as exc:
            raise DataError(f"vehicle slot {self.path}: {exc}") from exc
        if (slot, text) == self._taken:
            return None
        vehicle = vehicle_from_dict(parse_toml(text, source), source)
        if self.rk4_step is not None:
            vehicle = with_rk4_step(vehicle, self.rk4_step, "--rk4-step")
        pm = plant_model(vehicle, condition)
        self._taken = (slot, text)
        return pm

    def fly(self, wind: RampWind, period_s: float) -> tuple[PlantModel, CompiledCycle] | None:
        """:meth:`take`, with the cycle model the plant flies it with (``wind``); a vehicle sampled at
        another period than the process's ``period_s`` is refused (a bench's cycle is fixed)."""
        pm = self.take()
        if pm is None:
            return None
        cycle_model = CompiledCycle(pm, wind)
        if cycle_model.T != period_s:
            raise DataError(f"vehicle slot {self.path}: its vehicle samples every {cycle_model.T:g} s, this "
                            f"process every {period_s:g} s (start the plant with that vehicle)")
        return pm, cycle_model
