"""The flight software's side of a loop measurement, pure (no bus): arming the injection from an
authenticated commit, and handing the armed injection to the next run (docs/measure.md).

The node's ports pass MEAS_TONE and MEAS_COMMIT to :attr:`MeasurementPort.gate` and MEAS_AUTH to
:meth:`MeasurementPort.auth` (or all three to :meth:`MeasurementPort.frame`) and send the MEAS_ACK
it answers; at START it asks :meth:`MeasurementPort.start` for the run's
:class:`~flight_sw.injection.Injector` (None when nothing is armed: the law's δc goes out untouched).
An armed injection serves one run; RESET disarms it (:meth:`disarm`).

Refusals, in this order: INCOMPLETE, NOT_AUTHENTICATED, STALE_FRESHNESS (the gate), NOT_IN_STANDBY,
NO_TABLE, then :func:`flight_sw.injection.check` (BAD_CONFIG, BAD_FREQUENCY, OVER_HEADROOM). An
authentic commit refused in STANDBY leaves nothing armed (the operator's new intent failed); one refused
by the gate (incomplete, forged, replayed) changes nothing — it is not the key holder's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from bus_defs import dbc
from bus_defs.measure_ctrl import MeasureGate, MeasureRequest
from bus_defs.secoc import KeySource

from .injection import SIGNALS, InjectionConfig, Injector, Tone, check

__all__ = ["MeasurementPort", "config_of_request", "inject"]


def config_of_request(req: MeasureRequest) -> InjectionConfig:
    """The injection a request describes (signal index → name; tones as on the wire)."""
    signal = SIGNALS[req.signal] if 0 <= req.signal < len(SIGNALS) else "?"
    tones = tuple(Tone(float(t["FREQ"]), float(t["AMPLITUDE"]), float(t["PHASE"])) for t in req.tones)
    return InjectionConfig(signal=signal, tones=tones, ramp_cycles=req.ramp, run_cycles=req.run_cycles)


class MeasurementPort:
    """Staging, authentication and arming of the injection (one run at a time)."""

    def __init__(self, key: bytes | KeySource, consume: Callable[[int], bool], period_s: float) -> None:
        self.gate = MeasureGate(key, consume)
        self.T = period_s
        self.armed: InjectionConfig | None = None

    def frame(self, name: str, payload: bytes, values: Mapping, *, in_standby: bool,
              table: Any) -> dict | None:
        """Act on one measurement frame; the MEAS_ACK signals to send (on MEAS_AUTH), else None.
        ``table`` is the active parameter table (None before the first commit)."""
        if name == "MEAS_TONE":
            self.gate.tone(payload, values)
        elif name == "MEAS_COMMIT":
            self.gate.commit(payload, values)
        elif name == "MEAS_AUTH":
            return self.auth(int(values["AUTH_MAC"]), in_standby=in_standby, table=table)
        return None

    def auth(self, mac: int, *, in_standby: bool, table: Any) -> dict | None:
        """MEAS_AUTH: the MEAS_ACK signals to send when it closes a commit (else None)."""
        got = self.gate.auth(mac)
        return None if got is None else self._answer(got, in_standby=in_standby, table=table)

    def _answer(self, got: MeasureRequest | str, *, in_standby: bool, table: Any) -> dict:
        if isinstance(got, str):  # refused by the gate: nothing authentic arrived, nothing changes
            return _ack(got, None, armed=self.armed is not None)
        cfg = config_of_request(got)
        if not in_standby:
            reason = "NOT_IN_STANDBY"
        elif table is None:
            reason = "NO_TABLE"
        else:
            reason = check(cfg, float(table.bucket_limit), self.T)
        if reason == "OK":
            self.armed = cfg if cfg.signal != "OFF" else None
        elif in_standby:
            self.armed = None  # a refused commit leaves nothing armed
        return _ack(reason, cfg, armed=self.armed is not None)

    def disarm(self) -> None:
        self.armed = None
        self.gate.clear()

    def start(self, coeffs: Any) -> Injector | None:
        """START of a run: the armed injection for it (used up), or None."""
        cfg, self.armed = self.armed, None
        return None if cfg is None else Injector(cfg, self.T, coeffs)


def inject(injector: Injector | None, delta_c: float, limited: bool) -> tuple[float, bool, float | None]:
    """(the plant's command, bucket limited, the injected value or None) of one cycle: δc untouched
    without an armed injection (``injector`` None)."""
    if injector is None:
        return delta_c, limited, None
    u, e, clipped = injector.step(delta_c)
    return u, limited or clipped, e


def _ack(reason: str, cfg: InjectionConfig | None, *, armed: bool = False) -> dict:
    signal = SIGNALS.index(cfg.signal) if cfg is not None and cfg.signal in SIGNALS else 0
    return {"MEAS_REASON": dbc.enum_value("MEAS_ACK", "MEAS_REASON", reason), "MEAS_SIGNAL": signal,
            "ARMED": int(armed), "TONE_COUNT": 0 if cfg is None else min(len(cfg.tones), 32),
            "RUN_CYCLES": 0 if cfg is None else min(cfg.run_cycles, 65535)}
