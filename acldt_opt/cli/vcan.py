"""``acldt vcan up|down|status|shell``: the CAN bus (docs/vcan.md)."""

from __future__ import annotations


def vcan_main(argv: list[str]) -> int:
    """``acldt vcan``: the vcan bus commands (up, down, status, shell) with ``argv``; their exit code."""
    from bus_defs.vcan import vcan_main as main

    return main(argv)
