"""The evaluation journal: one JSON line per transient evaluation, so that an optimisation can be
resumed after a crash or Ctrl-C without redoing what was finished.

The first line is a header (``{"journal": 1, "header": {...}}``: case, method, backend, model,
vehicle, what the run was asked), every further line one evaluation ``{"key": ..., ...}`` under the
key its evaluator gives it (the bus evaluator: SHA-256 of the table's values, bit-exact, and of the
noise and seed; :func:`acldt_opt.bench.bus_evaluator.table_key`). Floats are stored as
``float.hex`` by the evaluator that writes them, so a replayed evaluation is the same bit
for bit and a deterministic optimiser fed from it follows the same path.

Each line is written whole and flushed (and fsynced) before the evaluation is used, so the file is
valid after a kill at any moment; a partial last line (the process died while writing it) is
ignored on resume.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

from ..errors import UsageError

VERSION: Final = 1


class Journal:
    """Append-only evaluation journal at ``path`` (``resume=True``: continue an existing one)."""

    def __init__(self, path: str | Path, header: Mapping[str, Any], *, resume: bool = False) -> None:
        self.path = Path(path)
        self.header = dict(header)
        self.entries: dict[str, dict[str, Any]] = {}
        self.replayed = 0  # evaluations answered from the journal
        self.written = 0  # evaluations appended by this run
        self._loaded: set[str] = set()  # keys read from the file, not yet replayed
        if resume:
            self._load()
        elif self.path.exists():
            raise UsageError(f"{self.path} exists: give --resume {self.path} to continue that run, "
                             "or another journal file")
        else:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._append({"journal": VERSION, "header": self.header})
            except OSError as exc:
                raise UsageError(f"cannot write the journal {self.path}: {exc.strerror}") from exc

    def _load(self) -> None:
        try:
            lines = self.path.read_text(encoding="utf-8").splitlines()
        except OSError as exc:
            raise UsageError(f"cannot read the journal {self.path}: {exc.strerror}") from exc
        rows = []
        for i, line in enumerate(lines):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                if i == len(lines) - 1:
                    break  # the process died while writing its last line
                raise UsageError(f"{self.path}:{i + 1}: not a journal line") from None
        if not rows or rows[0].get("journal") != VERSION:
            raise UsageError(f"{self.path}: not an evaluation journal of acldt optimize --via-bus")
        theirs = rows[0].get("header", {})
        differ = sorted(k for k in self.header if theirs.get(k) != self.header[k])
        if differ:
            raise UsageError(f"{self.path} is the journal of another run ("
                             + ", ".join(f"{k}: {theirs.get(k)!r}, now {self.header[k]!r}" for k in differ)
                             + "); resume it with the same arguments")
        for row in rows[1:]:
            if "key" in row:
                self.entries[row["key"]] = row
        self._loaded = set(self.entries)
        if lines and rows and len(rows) < len(lines):  # drop the partial last line before appending
            self.path.write_text("".join(json.dumps(r) + "\n" for r in rows), encoding="utf-8")

    def _append(self, row: Mapping[str, Any]) -> None:
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def get(self, key: str) -> dict[str, Any] | None:
        row = self.entries.get(key)
        if key in self._loaded:
            self._loaded.discard(key)
            self.replayed += 1
        return row

    def add(self, key: str, row: Mapping[str, Any]) -> None:
        entry = {"key": key, **row}
        self._append(entry)
        self.entries[key] = entry
        self.written += 1

    def summary(self) -> dict[str, Any]:
        return {"path": str(self.path), "evaluations": len(self.entries), "replayed": self.replayed,
                "written": self.written}
