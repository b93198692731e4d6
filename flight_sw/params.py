"""The autopilot's parameter table, declared once: name, unit, default, range, wire format.

The same declarations serve the control law, the upload protocol (wire format and range checks), the
optimiser's absolute bounds, the ``--params`` file checks and the docs. Indices are stable: they are
the multiplexer values of PARAM_SET on the bus.

Sign convention of the load-relief gains (one convention in the whole project):
θ_LR = LP_τLR( KV_LR·ΔV_N + KD_LR·δ_m ). Cases 1–2 were published in this convention; the study's
fourth-order cases (3–6) print KD_LR with the opposite sign and are converted when loaded
(``acldt_opt.analysis.cases``; spec §8).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .errors import ParamError as ParamError  # re-exported: raised by every check here


@dataclass(frozen=True)
class ParamSpec:
    """One parameter of the table: its index on the bus, name, unit, default, allowed range
    [lo, hi], meaning, whether it is a design variable, and its wire format."""
    index: int
    name: str
    unit: str
    default: float
    lo: float
    hi: float
    doc: str
    design: bool  # a free variable of the ACLDT decision vector X
    wire: str = "float32"


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec(0, "k_f", "-", 1.9824, 0.05, 10.0, "forward-path gain K_F", True),
    ParamSpec(1, "zero", "-", 0.05009, 1e-4, 5.0, "bending-filter zero a (w-plane)", True),
    ParamSpec(2, "pole1", "-", 0.02231, 1e-4, 5.0, "bending-filter pole b (w-plane)", True),
    ParamSpec(3, "pole2", "-", 1.3784, 1e-3, 20.0, "fourth-order filter pole c (w-plane)", True),
    ParamSpec(4, "tau_est", "s", 0.3335, 0.01, 10.0, "rate-estimator complementary time constant", True),
    ParamSpec(5, "kfb", "s", 0.2796, 0.0, 2.0, "rate feedback gain KFB", True),
    ParamSpec(6, "kv_lr", "rad/(ft/s)", 0.2949, -20.0, 20.0, "load-relief gain on ΔV_N", True),
    ParamSpec(7, "kd_lr", "rad/rad", 0.0, -50.0, 50.0, "load-relief gain on δ_m", True),
    ParamSpec(8, "tau_lr", "s", 1.0507, 0.01, 30.0, "load-relief low-pass time constant", True),
    ParamSpec(9, "c_v", "1/ft", 0.0, -1.0, 1.0, "estimator coefficient on ΔV_N (from the vehicle)", False),
    ParamSpec(10, "c_d", "1/s", 0.0, -10.0, 10.0, "estimator coefficient on δ_m (from the vehicle)", False),
    ParamSpec(11, "mag_limit", "rad", math.radians(3.0), 1e-3, 0.5, "attitude-error magnitude limit", False),
    ParamSpec(12, "bucket_limit", "rad", math.radians(6.0), 1e-3, 0.2, "command (bucket) limit", False),
    ParamSpec(13, "filter_order", "-", 4.0, 1.0, 4.0, "bending filter: 1 = first order, 4 = fourth", False),
    ParamSpec(14, "theta_c", "rad", 0.0, -0.5, 0.5, "attitude command (held in the transient)", False),
    ParamSpec(15, "filter_unit_dc", "-", 1.0, 0.0, 1.0,
              "bending filter scaled to unit DC gain (1) or as printed, DC gain a/b (0)", False),
)

BY_NAME: dict[str, ParamSpec] = {p.name: p for p in PARAMS}
DESIGN_NAMES: tuple[str, ...] = tuple(p.name for p in PARAMS if p.design)




@dataclass(frozen=True)
class ParamTable:
    """A complete, validated autopilot parameter table (SI-ish units: rad, s, ft)."""

    k_f: float
    zero: float
    pole1: float
    pole2: float
    tau_est: float
    kfb: float
    kv_lr: float
    kd_lr: float
    tau_lr: float
    c_v: float
    c_d: float
    mag_limit: float
    bucket_limit: float
    filter_order: float
    theta_c: float
    filter_unit_dc: float

    @property
    def fourth_order(self) -> bool:
        """Whether the bending filter is fourth order (else first order)."""
        return int(self.filter_order) == 4

    def bending_sections(self) -> list[tuple[list[float], list[float]]]:
        """The bending filter of this table as w-plane sections."""
        from .filters import bending_filter_w

        order = int(self.filter_order)
        return bending_filter_w(order, self.zero, self.pole1, self.pole2 if order == 4 else None,
                                unit_dc=bool(self.filter_unit_dc))

    def as_dict(self) -> dict[str, float]:
        """Every parameter by name, in the table's order."""
        return {p.name: getattr(self, p.name) for p in PARAMS}

    def replace(self, **changes: float) -> ParamTable:
        """A new table with ``changes`` applied, checked again (a value out of range: ParamError)."""
        d = self.as_dict()
        d.update(changes)
        return make_table(d)


def wire_round(value: float) -> float:
    """The value as PARAM_SET carries it: rounded to the nearest IEEE-754 binary32 (±inf beyond)."""
    try:
        return struct.unpack("<f", struct.pack("<f", value))[0]
    except OverflowError:
        return math.copysign(math.inf, value)


def in_range(spec: ParamSpec, value: float) -> bool:
    """The one range rule of every checker (``evaluate``, ``--params``, the optimiser's bounds, the
    flight software): ``value`` and the bounds are compared as the binary32 numbers the wire carries,
    so a design inside the documented range always uploads."""
    return wire_round(spec.lo) <= wire_round(value) <= wire_round(spec.hi)


def check_value(name: str, value: Any) -> float:
    """Check one parameter value against its declaration (:func:`in_range`); return it as float."""
    spec = BY_NAME.get(name)
    if spec is None:
        raise ParamError(f"unknown parameter '{name}'; known: {', '.join(BY_NAME)}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamError(f"parameter '{name}' must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ParamError(f"parameter '{name}' must be finite, got {value!r}")
    if not in_range(spec, v):
        raise ParamError(f"parameter '{name}' = {value!r} is out of range [{spec.lo:g}, {spec.hi:g}] "
                         f"{spec.unit}".rstrip())
    if name == "filter_order" and v not in (1.0, 4.0):
        raise ParamError(f"parameter 'filter_order' must be 1 or 4, got {value!r}")
    if name == "filter_unit_dc" and v not in (0.0, 1.0):
        raise ParamError(f"parameter 'filter_unit_dc' must be 0 or 1, got {value!r}")
    return v


def make_table(values: Mapping[str, Any]) -> ParamTable:
    """Build a complete table; every parameter must be given (no silent defaults)."""
    missing = [p.name for p in PARAMS if p.name not in values]
    if missing:
        raise ParamError(f"missing parameter(s): {', '.join(missing)}")
    unknown = sorted(set(values) - set(BY_NAME))
    if unknown:
        raise ParamError(f"unknown parameter(s): {', '.join(unknown)}; known: {', '.join(BY_NAME)}")
    return ParamTable(**{p.name: check_value(p.name, values[p.name]) for p in PARAMS})


def default_table() -> ParamTable:
    """The table of every parameter's default value."""
    return make_table({p.name: p.default for p in PARAMS})
