"""The flight software's authenticated cycle frames (docs/security.md), free of the bus and the clock.

:class:`CycleLink` holds one run's authentication state: the SENSORS_AUTH verifier (a sensor set is
used only once its authenticator vouches for it; a forged frame that came first is dropped and
counted), the signers of ACT_AUTH and FSW_TLM_AUTH, the last command sent (the watchdog's hold sends
its very bytes again), the run's end report (FSW_REPORT_1..3, FSW_REPORT_AUTH: the table that
flew) and the authenticated heartbeat (STATUS_FSW, FAULTS_FSW, SEC_STATUS, SEC_STATUS_AUTH). The
node (:mod:`flight_sw.node`) hands it frames and a sender (:class:`bus_defs.node_runtime.FrameSender`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from bus_defs import dbc
from bus_defs.cycle_auth import CycleSigner, CycleVerifier, saturated

from .param_store import ParamStore
from .rate_group import CYCLE_MOD, FAULT, STANDBY, Command, RateGroup
from .telemetry import run_report

__all__ = ["CycleLink"]

_ACT_CMD = dbc.frame_id("ACT_CMD")


class CycleLink:
    """A run's authenticated frames under ``key``; :meth:`start` at each START."""

    def __init__(self, key: bytes) -> None:
        self.key = key
        #: the sensor frames of a cycle, used only once SENSORS_AUTH vouches for them
        self.sensors = CycleVerifier(key, "SENSORS_AUTH")
        self.act = CycleSigner(key, "ACT_AUTH")
        self.tlm = CycleSigner(key, "FSW_TLM_AUTH")
        self.start(0)

    def start(self, run_freshness: int) -> None:
        """A new run, bound to its START's freshness value: nothing of an earlier run is used."""
        self.run_freshness = run_freshness
        self.sensors.start(run_freshness)
        self.assembler = dbc.CycleAssembler("SENSORS")
        self.last_act: tuple[int, bytes] | None = None  # (cycle, ACT_CMD payload) last sent
        self.saturation: dict[str, int] = {}  # the last FSW_TLM_5 digest (the report's)

    def sensor_frame(self, got: dbc.Received) -> None:
        """A sensor frame of the expected cycle: a candidate until its authenticator."""
        assert got.values is not None and got.name is not None
        self.sensors.frame(got.name, int(got.values["CYCLE"]), got.payload)

    def sensor_auth(self, got: dbc.Received, confirm: Callable[[int, bytes], int]) -> dbc.CycleSet | None:
        """SENSORS_AUTH: the sensor set it vouches for (its E2E counters checked by ``confirm``), or None."""
        assert got.values is not None
        released = self.sensors.release(int(got.values["CYCLE"]), int(got.values["AUTH_MAC"]), confirm)
        cycle_set = None
        for name, (payload, values) in (released or {}).items():
            cycle_set = self.assembler.add(dbc.Received(dbc.FrameCheck.OK, dbc.frame_id(name), name, values,
                                                        timestamp=got.timestamp, payload=payload))
        return cycle_set

    def send_telemetry(self, out: Any, k: int, frames: list[tuple[str, dict]], measuring: bool) -> None:
        """FSW_TLM_1..6 [, FSW_TLM_MEAS] of cycle k, then FSW_TLM_AUTH."""
        out.send_group(self.tlm, self.run_freshness, k, frames, int(measuring))

    def send_command(self, out: Any, cmd: Command, mode: int) -> None:
        """ACT_CMD of ``cmd`` and its ACT_AUTH (the plant uses the command only with it)."""
        sent = out.send_group(self.act, self.run_freshness, cmd.cycle, [("ACT_CMD", {
            "FSW_MODE": mode, "MAG_LIM": cmd.mag_limited, "BUCKET_LIM": cmd.bucket_limited,
            "CYCLE_ECHO": cmd.cycle % CYCLE_MOD, "DELTA_C": cmd.delta_c})])
        if sent is not None:
            self.last_act = (cmd.cycle, sent[0])

    def hold(self, out: Any, cmd: Command, mode: int) -> None:
        """The watchdog's hold: the last ACT_CMD again, byte for byte (its E2E counter too: the plant's
        counter history sees one frame, not a jump), with its ACT_AUTH; before any command of the
        run, a new one."""
        if self.last_act is None or self.last_act[0] != cmd.cycle:
            self.send_command(out, cmd, mode)
            return
        with out.batch():
            out.io.send(_ACT_CMD, self.last_act[1])
            out.send("ACT_AUTH", {"CYCLE_ECHO": cmd.cycle % CYCLE_MOD,
                                  "AUTH_MAC": self.act.mac(self.run_freshness, cmd.cycle, self.last_act[1:])})

    def send_heartbeat(self, out: Any, mode: int, params: ParamStore, overruns: int, faults: dbc.FaultCounters) -> None:
        """The heartbeat: STATUS_FSW (mode, the active table), FAULTS_FSW, SEC_STATUS (the counters), then
        SEC_STATUS_AUTH over the three, bound to the freshness value SEC_STATUS tells (docs/security.md)."""
        out.send_report(self.key, "SEC_STATUS_AUTH", params.freshness, [
            ("STATUS_FSW", {"FSW_MODE": mode, "PARAM_CRC": params.active_crc, "OVERRUNS": min(overruns, 255),
                            "PARAM_TXN": params.active_txn}),
            ("FAULTS_FSW", faults.as_signals()),
            ("SEC_STATUS", {"FRESHNESS": params.freshness, "TABLE_VERSION": params.version})])

    def send_report(self, out: Any, rate_group: RateGroup, params: ParamStore, cycles: int | None = None) -> None:
        """The run's end (``rate_group`` in FAULT, or just stopped after ``cycles`` law steps): the
        table that flew (``params``), the run's counters, what the sensor gate refused, the saturation
        digest; FSW_REPORT_AUTH over them, bound to the run's START."""
        out.send_report(self.key, "FSW_REPORT_AUTH", self.run_freshness, run_report(
            FAULT if rate_group.mode == FAULT else STANDBY, params.version, params.active_crc,
            rate_group.cycles if cycles is None else cycles, rate_group.published_overruns,
            saturated(self.sensors.counters), self.saturation))
