"""The exceptions of ``plant_sim``: one base, :class:`PlantSimError`."""

from __future__ import annotations


class PlantSimError(Exception):
    """Base of every error raised by ``plant_sim``."""


class DataError(PlantSimError, ValueError):
    """A data file (vehicle, case, parameter set) is malformed; the message names what and where."""
