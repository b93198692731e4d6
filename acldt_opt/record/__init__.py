"""Rerun recordings made in this process: the transient's histories, the frequency response, the
optimiser's iterations, their blueprints, and the same histories as CSV.

* :mod:`.transient` — per-cycle histories of ``simulate(record=True)`` on ``sim_time`` / ``cycle``;
* :mod:`.frequency` — Bode gain/phase (timeline ``log10_omega``) with the margins marked, Nichols;
* :mod:`.optimizer` — :class:`OptimizerTelemetry`: one ``iteration`` entry per history row;
* :mod:`.blueprint` — the layouts shipped with the recordings;
* :mod:`.csv_export` — the histories as CSV files;
* :mod:`.session` — :func:`recording`: a stream to a ``.rrd`` file and/or a viewer, closed on exit.

Depends on :mod:`acldt_opt.analysis` (and ``bus_defs.recorder`` for the sinks) only; ``rerun`` is
imported when a recording is made.
"""

from __future__ import annotations

from .session import recording

__all__ = ["recording"]
