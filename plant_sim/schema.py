"""Declarative validation of TOML tables into frozen dataclasses.

Each numeric dataclass field carries its unit and allowed range in ``metadata``; :func:`build` checks
a TOML table against the dataclass (missing keys, unknown keys, types, finiteness, range) and raises
:class:`DataError` with a message naming the file, the table, the key and the allowed range.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, TypeVar

from .errors import DataError as DataError  # re-exported

T = TypeVar("T")




def spec(lo: float, hi: float, unit: str, doc: str = "") -> dict[str, Any]:
    """Field metadata: the closed allowed range ``[lo, hi]`` and the unit."""
    return {"lo": lo, "hi": hi, "unit": unit, "doc": doc}


def param(lo: float, hi: float, unit: str, doc: str = "") -> Any:
    """A required numeric dataclass field with its range and unit."""
    return dataclasses.field(metadata=spec(lo, hi, unit, doc))


def check_number(where: str, key: str, value: Any, meta: Mapping[str, Any]) -> float:
    """Return ``value`` as a float, or raise :class:`DataError` naming ``where.key`` and the range."""
    lo, hi, unit = meta["lo"], meta["hi"], meta["unit"]
    rng = f"[{lo:g}, {hi:g}] {unit}".rstrip()
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataError(f"{where}: '{key}' must be a number in {rng}, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise DataError(f"{where}: '{key}' must be finite, got {value!r} (allowed {rng})")
    if not (lo <= v <= hi):
        raise DataError(f"{where}: '{key}' = {value!r} is out of range; allowed {rng}")
    return v


def build(cls: type[T], table: Any, where: str, nested: Mapping[str, Any] | None = None) -> T:
    """Build dataclass ``cls`` from TOML ``table``.

    Numeric fields are validated with their metadata; string fields must be strings; fields named in
    ``nested`` are passed through already built (they are validated by the caller).
    """
    if not isinstance(table, Mapping):
        raise DataError(f"{where}: expected a table, got {type(table).__name__}")
    nested = dict(nested or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(fields) - set(nested))
    if unknown:
        raise DataError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; allowed: "
                        f"{', '.join(sorted(set(fields) - set(nested)))}")
    values: dict[str, Any] = {}
    for name, f in fields.items():
        if name in nested:
            values[name] = nested[name]
            continue
        if name not in table:
            if f.default is not dataclasses.MISSING:
                continue
            meta = f.metadata
            hint = f" ({meta['unit']}, allowed [{meta['lo']:g}, {meta['hi']:g}])" if "lo" in meta else ""
            raise DataError(f"{where}: missing key '{name}'{hint}")
        value = table[name]
        if "lo" in f.metadata:
            values[name] = check_number(where, name, value, f.metadata)
        elif f.type in ("str", str):
            if not isinstance(value, str):
                raise DataError(f"{where}: '{name}' must be a string, got {value!r}")
            values[name] = value
        elif f.type in ("bool", bool):
            if not isinstance(value, bool):
                raise DataError(f"{where}: '{name}' must be true or false, got {value!r}")
            values[name] = value
        else:
            values[name] = value
    return cls(**values)


def describe(cls: type) -> list[tuple[str, str, float, float, str]]:
    """(name, unit, lo, hi, doc) for every numeric field of ``cls``: for docs and reports."""
    out = []
    for f in dataclasses.fields(cls):
        m = f.metadata
        if "lo" in m:
            out.append((f.name, m["unit"], m["lo"], m["hi"], m.get("doc", "")))
    return out
