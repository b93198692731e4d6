"""The flight-software process's settings and command line (defaults, the debug delay).
Requirements: docs/fsw_process.md (FSWP-11, FSWP-13, FSWP-14)."""

from __future__ import annotations

import pytest

from flight_sw.config import FSW_BACKEND, FswConfig, config_from_args, parser

KEY = bytes(range(7, 39))  # a test key (the process itself reads the bench key file: docs/security.md)


def test_the_process_runs_the_fixed_law_unless_told_otherwise() -> None:
    assert FSW_BACKEND == "fixed"
    assert FswConfig(key=KEY).backend == "fixed"
    assert config_from_args(parser().parse_args([])).backend == "fixed"
    assert config_from_args(parser().parse_args(["--backend", "float64"])).backend == "float64"


def test_the_debug_delay_is_off_by_default_and_checked() -> None:
    cfg = config_from_args(parser().parse_args([]))
    assert cfg.debug_delay_cycle is None
    cfg = config_from_args(parser().parse_args(["--debug-delay-cycle", "200"]))
    assert (cfg.debug_delay_cycle, cfg.debug_delay_ms) == (200, 15.0)
    with pytest.raises(ValueError, match="--debug-delay-cycle"):
        FswConfig(key=KEY, debug_delay_cycle=-1)
    with pytest.raises(ValueError, match="--debug-delay-ms"):
        FswConfig(key=KEY, debug_delay_cycle=3, debug_delay_ms=5000.0)


def test_the_process_steps_the_compiled_law_unless_told_to_step_numpy() -> None:
    assert FswConfig(key=KEY).numpy_law is False
    assert config_from_args(parser().parse_args([])).numpy_law is False
    assert config_from_args(parser().parse_args(["--numpy-law"])).numpy_law is True
