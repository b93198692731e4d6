"""Reading Rerun recordings back in tests, with rerun-sdk's own reader (``rerun.chunk.RrdReader``
and its dataframe API; needs the ``catalog`` extra: datafusion and pandas)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def store(path: str | Path):
    """The recording's chunk store (every chunk of the file, collected)."""
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).stream().collect()


def entities(st) -> set[str]:
    """Every entity path of the recording."""
    return set(st.schema().entity_paths())


def series(st, entity: str, index: str, component: str = "Scalars:scalars") -> tuple[np.ndarray, np.ndarray]:
    """(index values, component values) of one entity on one timeline, in index order.

    Durations come back as seconds, sequences as integers; a scalar component as floats."""
    table = st.reader(index=index, contents=entity).to_arrow_table()
    col = f"{entity}:{component}"
    if col not in table.column_names or table.num_rows == 0:
        return np.zeros(0), np.zeros(0)
    idx = table.column(index)
    if str(idx.type).startswith("duration"):
        t = np.asarray(idx.cast("int64").to_numpy(zero_copy_only=False), dtype=float) / 1e9
    else:
        t = np.asarray(idx.to_numpy(zero_copy_only=False))
    values = [v[0] if v is not None and len(v) else np.nan for v in table.column(col).to_pylist()]
    if not component.startswith("Scalars"):
        out = np.empty(len(values), dtype=object)
        out[:] = values
        return t, out
    return t, np.asarray(values, dtype=float)
