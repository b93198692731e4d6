"""The plant's authenticated cycle frames (docs/security.md), free of the bus and the clock.

:class:`CycleLink` holds one run's authentication state: the ACT_AUTH verifier (a command is taken
only once its authenticator vouches for it; a forged ACT_CMD that came first is dropped and counted),
the signers of TRUTH_AUTH and SENSORS_AUTH, the run's result with what the gate refused
(SIM_MAX_ALPHA, SIM_RESULT, PLANT_REPORT, SIM_RESULT_AUTH), and the authenticated heartbeat
(STATUS_PLANT, FAULTS_PLANT, STATUS_PLANT_AUTH). The node (:mod:`plant_sim.node`) hands it
frames and a sender (:class:`bus_defs.node_runtime.FrameSender`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from bus_defs import dbc
from bus_defs.cycle_auth import CycleSigner, CycleVerifier, saturated

from .frames import RunRecord, result_frames

__all__ = ["CycleLink"]


class CycleLink:
    """A run's authenticated frames under ``key``; :meth:`start` at each transient's start."""

    def __init__(self, key: bytes) -> None:
        self.key = key
        self.commands = CycleVerifier(key, "ACT_AUTH")
        self.signers = (CycleSigner(key, "TRUTH_AUTH"), CycleSigner(key, "SENSORS_AUTH"))  # in sending order
        self.run_freshness = 0

    def start(self, run_freshness: int) -> None:
        """A new run, bound to its START's freshness value: commands of this run only."""
        self.run_freshness = run_freshness
        self.commands.start(run_freshness)

    def command_frame(self, got: dbc.Received) -> None:
        """An ACT_CMD the gate let through: a candidate until its ACT_AUTH."""
        assert got.values is not None
        self.commands.frame("ACT_CMD", int(got.values["CYCLE_ECHO"]), got.payload)

    def command_auth(self, got: dbc.Received, confirm: Callable[[int, bytes], int]) -> Mapping | None:
        """ACT_AUTH: the signals of the ACT_CMD it vouches for (its E2E counter checked by ``confirm``), or None."""
        assert got.values is not None
        released = self.commands.release(int(got.values["CYCLE_ECHO"]), int(got.values["AUTH_MAC"]), confirm)
        return None if released is None else released["ACT_CMD"][1]

    def send_cycle(self, out: Any, k: int, frames: list[tuple[str, dict]]) -> None:
        """Cycle k's frames, each group followed by its authenticator: TRUTH_1..9, TRUTH_AUTH, SENSORS_IMU,
        SENSORS_NOZ, SENSORS_AUTH."""
        for signer in self.signers:
            out.send_group(signer, self.run_freshness, k, [f for f in frames if f[0] in signer.frames])

    def send_heartbeat(self, out: Any, status: dict, faults: dbc.FaultCounters, freshness: int) -> None:
        """The heartbeat: STATUS_PLANT (``status``), FAULTS_PLANT, then STATUS_PLANT_AUTH over both, bound to
        the last command obeyed by its ``freshness`` (the answer to a RESET, a run's progress: docs/security.md)."""
        out.send_report(self.key, "STATUS_PLANT_AUTH", freshness,
                        [("STATUS_PLANT", status), ("FAULTS_PLANT", faults.as_signals())])

    def send_result(self, out: Any, info: RunRecord, state: int, vehicle_crc: int) -> None:
        """The result (SIM_MAX_ALPHA, SIM_RESULT, PLANT_REPORT, PLANT_REPORT_2 naming the vehicle flown), then
        SIM_RESULT_AUTH bound to the run's START."""
        out.send_report(self.key, "SIM_RESULT_AUTH", self.run_freshness,
                        result_frames(info, state, saturated(self.commands.counters), vehicle_crc))
