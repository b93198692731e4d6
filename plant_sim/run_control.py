"""The plant's run control, pure (no bus, no clock): the state machine of STATUS_PLANT.PLANT_STATE,
the run a RESET loads, the START it waits for, the measurement run armed for it, and the gate that
lets only the expected ACT_CMD through.

States: IDLE → (RESET, nominal condition) READY → (START) RUNNING → STOPPED (completed, diverged or
aborted) or TIMEOUT (lockstep: no command); a RESET for a condition this plant does not fly → FAULT.
The node (:mod:`plant_sim.node`) acts on what :meth:`RunControl.command` answers.
Requirements: docs/plant_process.md.
"""

from __future__ import annotations

import logging
from typing import Final

from bus_defs import dbc
from bus_defs.measure_ctrl import MAX_RUN_CYCLES, MeasureRequest

from .config import VehicleSlot
from .frames import CYCLE_MOD, NOMINAL, RunRecord, run_record_of_sim_ctrl
from .kernel import CompiledCycle
from .schema import DataError
from .vehicle import PlantModel, flown_crc
from .wind import RampWind

__all__ = ["ABORT", "CMD", "HEARTBEAT", "RESULT", "STATE", "RunControl"]

log = logging.getLogger("plant_sim.node")

STATE: Final = {n: dbc.enum_value("STATUS_PLANT", "PLANT_STATE", n)
                for n in ("IDLE", "READY", "RUNNING", "STOPPED", "TIMEOUT", "FAULT")}
CMD: Final = {n: dbc.enum_value("SIM_CTRL", "CMD", n) for n in ("RESET", "START", "STOP")}
#: what the node is to do after an authentic SIM_CTRL (:meth:`RunControl.command`)
ABORT: Final = "abort"          # a STOP/RESET during a run: end the transient
HEARTBEAT: Final = "heartbeat"  # a RESET: the new state at once
RESULT: Final = "result"        # a STOP after a run: the result again, on demand


class RunControl:
    """The plant's run-control state: ``state``, ``info`` (the loaded run), ``cycle``, the pending
    START, the measurement run armed (``measure_cycles``) and the newest command (``latest_cmd``)."""

    def __init__(self, pm: PlantModel, cycle_model: CompiledCycle, n_cycles: int,
                 slot: VehicleSlot | None = None) -> None:
        self.pm = pm
        self.cycle_model = cycle_model
        #: what the plant flies, named in every result (PLANT_REPORT_2.VEHICLE_CRC, authenticated)
        self.vehicle_crc = flown_crc(pm)
        self.slot = slot  # a vehicle handed over, taken at a RESET (docs/plant_process.md PLANT-14)
        self.n_cycles = n_cycles
        self.state = STATE["IDLE"]
        self.info = RunRecord()
        self.cycle = 0
        self.pending_start: int | None = None  # SIM_MODE of a START to run
        self.latest_cmd: tuple[int, float] | None = None  # (echo, δc) of the newest ACT_CMD
        #: a measurement run (docs/measure.md): no wind, RUN_CYCLES cycles; armed for one START
        self.measure_cycles: int | None = None
        self.run_cycles: int | None = None  # the measurement run the pending START runs
        self.run_fv = 0  # freshness of the START of the last run: its result is bound to it

    def command(self, v: dict, freshness: int, *, running: bool) -> str | None:
        """An authentic SIM_CTRL (signals ``v``, released with ``freshness``): what the node does next."""
        cmd = int(v["CMD"])
        if running and cmd in (CMD["STOP"], CMD["RESET"]):
            return ABORT
        if cmd == CMD["RESET"]:
            self.reset(run_record_of_sim_ctrl(v))
            return HEARTBEAT
        if cmd == CMD["START"]:
            if self.state == STATE["READY"]:
                self.pending_start = int(v["SIM_MODE"])
                self.run_cycles, self.measure_cycles = self.measure_cycles, None  # used up by this run
                self.run_fv = freshness
            else:
                log.warning("plant: START ignored in state %s", self.state)
        elif cmd == CMD["STOP"] and self.state in (STATE["STOPPED"], STATE["TIMEOUT"]):
            return RESULT
        return None

    def reset(self, info: RunRecord) -> None:
        """RESET: take the vehicle the slot hands over, if it changed; load the run (READY), or FAULT
        for a condition this plant does not fly or a vehicle handed over that it cannot."""
        self.info = info
        self.measure_cycles = None  # RESET disarms a measurement run
        self.cycle = 0
        try:
            taken = None if self.slot is None else self.slot.fly(self.cycle_model.wind, self.cycle_model.T)
        except DataError as exc:
            self.refuse(str(exc))
            return
        if taken is not None:
            self.fly(*taken)
            log.info("plant: flying vehicle CRC 0x%08X from this RESET on", self.vehicle_crc)
        if info.condition != NOMINAL:
            log.error("plant: condition %d not available (this plant flies %s only)",
                      info.condition, self.pm.condition.name)
            self.info = RunRecord()  # nothing loaded (CASE_NUM 0); the DBC lists no such condition
            self.state = STATE["FAULT"]
        else:
            self.state = STATE["READY"]

    def fly(self, pm: PlantModel, cycle_model: CompiledCycle) -> None:
        """From the next run on, the plant flies ``pm`` (a vehicle handed over at a RESET)."""
        self.pm, self.cycle_model, self.vehicle_crc = pm, cycle_model, flown_crc(pm)

    def refuse(self, why: str) -> None:
        """The RESET just taken cannot be flown (``why``: a vehicle handed over that cannot): FAULT,
        nothing loaded."""
        log.error("plant: RESET refused: %s", why)
        self.info = RunRecord()
        self.state = STATE["FAULT"]

    def begin(self, sim_mode: int) -> RunRecord:
        """A transient starts in ``sim_mode``: RUNNING, no command yet, not valid until completed."""
        self.info.sim_mode = sim_mode
        self.latest_cmd = None
        self.state = STATE["RUNNING"]
        self.info.valid = False
        return self.info

    def finish(self, end_state: int) -> None:
        """The transient ended in ``end_state`` (STOPPED or TIMEOUT) after ``info.cycles`` cycles."""
        self.state = end_state
        self.cycle = self.info.cycles

    def act_cmd_gate(self, echo: int) -> bool | None:
        """ACT_CMD is used only during a run and only if it echoes a cycle newer than the last
        command taken and not after the current one (a replay, a held re-send or a frame of another
        run is refused before it can touch the receiver's state: docs/security.md)."""
        if self.state != STATE["RUNNING"]:
            return None
        behind = (self.cycle - echo) % CYCLE_MOD  # 0: the current cycle
        if self.latest_cmd is None:
            return behind <= min(self.cycle, CYCLE_MOD // 2)  # a run starts at cycle 0
        if behind >= CYCLE_MOD // 2:
            return False  # ahead of the plant
        return 0 < (echo - self.latest_cmd[0]) % CYCLE_MOD < CYCLE_MOD // 2

    def take_command(self, v) -> None:
        """An authenticated ACT_CMD (the gate let it through, its ACT_AUTH vouched for it): the newest
        command; None (nothing authenticated) changes nothing."""
        if v is not None:
            self.latest_cmd = (int(v["CYCLE_ECHO"]), float(v["DELTA_C"]))

    def take_start(self) -> int | None:
        """The SIM_MODE of the START to run now (once), or None."""
        mode, self.pending_start = self.pending_start, None
        return mode

    def answered(self, echo: int) -> bool:
        """Whether the newest command echoes ``echo``."""
        return self.latest_cmd is not None and self.latest_cmd[0] == echo

    def arm(self, req: MeasureRequest) -> str:
        """Arm (or, with signal OFF, disarm) a wind-free run of ``req.run_cycles`` cycles."""
        if self.state == STATE["RUNNING"]:
            return "NOT_IN_STANDBY"
        if not 0 <= req.signal <= 2 or not 1 <= req.run_cycles <= MAX_RUN_CYCLES:
            self.measure_cycles = None
            return "BAD_CONFIG"
        self.measure_cycles = req.run_cycles if req.signal != 0 else None
        return "OK"

    def run_model(self, T: float) -> tuple[CompiledCycle, int]:
        """The cycle model and length of the run starting: the design wind's, or a measurement run's
        (the same plant with a zero wind, as long as armed)."""
        cycles, self.run_cycles = self.run_cycles, None
        if cycles is None:
            return self.cycle_model, self.n_cycles
        half = cycles * T / 2.0
        return CompiledCycle(self.pm, RampWind(peak_deg=0.0, rise_s=half, fall_s=half)), cycles
