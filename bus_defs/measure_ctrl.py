"""Arming a loop measurement over the bus, shared by the flight software and the plant (docs/measure.md).

A measurement is armed SecOC style, like a parameter commit (docs/security.md): the tuner stages
the tones (MEAS_TONE, E2E protected, one per index 0..n−1), then sends MEAS_COMMIT {MEAS_SIGNAL,
TONE_COUNT, RAMP, RUN_CYCLES, FRESHNESS} and MEAS_AUTH {AUTH_MAC} = the 64 most significant bits of
HMAC-SHA-256(key, ``"acldt-measure/1"`` ‖ 0 ‖ FRESHNESS ‖ MEAS_COMMIT bytes 0..3 ‖ each staged
MEAS_TONE's bytes 1..7 without the E2E counter nibble, in index order). :class:`MeasureGate` holds
the staged frames and releases the request only when it is complete, the MAC is right and the
receiver's ``consume(freshness)`` accepts the freshness value (above the last one, stored). What the
request means (tones, the run) is each node's business: this module knows only the wire.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final

from . import secoc

__all__ = ["MAX_RUN_CYCLES", "MEAS_DOMAIN", "MeasureGate", "MeasureRequest", "measure_mac"]

#: The longest measurement run both nodes accept (200 s: the plant's wind-free run is a zero ramp wind
#: of 2 x 100 s, the longest ramp its wind data allow).
MAX_RUN_CYCLES: Final = 20000
#: Domain of the measurement commit's MAC.
MEAS_DOMAIN: Final = b"acldt-measure/1"
#: Bytes of MEAS_COMMIT the MAC covers besides the freshness value (MEAS_SIGNAL … RUN_CYCLES).
_COMMIT_BYTES: Final = 4


def measure_mac(key: bytes, freshness: int, commit: bytes, tones: list[bytes]) -> int:
    """MEAS_AUTH.AUTH_MAC of the MEAS_COMMIT payload ``commit`` and the staged MEAS_TONE payloads."""
    return secoc.mac64(key, MEAS_DOMAIN, freshness, bytes(commit[:_COMMIT_BYTES]),
                       *(secoc.authenticated_bytes(t) for t in tones))


@dataclass(frozen=True)
class MeasureRequest:
    """An authentic, fresh measurement commit: its MEAS_COMMIT signals and the tones' signals in
    index order (each a mapping with FREQ, AMPLITUDE, PHASE)."""

    signal: int
    ramp: int
    run_cycles: int
    freshness: int
    tones: tuple[Mapping[str, float], ...]


class MeasureGate:
    """Stages MEAS_TONE frames and the MEAS_COMMIT; :meth:`auth` answers its MEAS_AUTH with the
    request or the DBC reason label of the refusal (``INCOMPLETE``, ``NOT_AUTHENTICATED``,
    ``STALE_FRESHNESS``, in that order; an authentic, fresh commit uses its freshness value up).
    Every attempt clears what was staged."""

    def __init__(self, key: bytes | secoc.KeySource, consume: Callable[[int], bool]) -> None:
        self._key = key  # the key, or a key ring (its current key at each commit)
        self.consume = consume
        self.refused = 0
        self._tones: dict[int, tuple[bytes, Mapping]] = {}
        self._commit: tuple[bytes, Mapping] | None = None

    key = property(lambda self: secoc.key_of(self._key), doc="the key now (a key ring's current one)")

    def tone(self, payload: bytes, values: Mapping) -> None:
        self._tones[int(values["TONE_INDEX"])] = (bytes(payload), values)

    def commit(self, payload: bytes, values: Mapping) -> None:
        self._commit = (bytes(payload), values)

    def clear(self) -> None:
        self._tones, self._commit = {}, None

    def auth(self, mac: int) -> MeasureRequest | str | None:
        """The request, a refusal reason, or None for a MEAS_AUTH with no MEAS_COMMIT before it."""
        commit, tones = self._commit, self._tones
        self.clear()
        if commit is None:
            self.refused += 1
            return None
        payload, v = commit
        count = int(v["TONE_COUNT"])
        if any(i not in tones for i in range(count)):
            self.refused += 1
            return "INCOMPLETE"
        fresh = int(v["FRESHNESS"])
        staged = [tones[i][0] for i in range(count)]
        if not secoc.mac_equal(mac, measure_mac(self.key, fresh, payload, staged)):
            self.refused += 1
            return "NOT_AUTHENTICATED"
        if not self.consume(fresh):
            self.refused += 1
            return "STALE_FRESHNESS"
        return MeasureRequest(signal=int(v["MEAS_SIGNAL"]), ramp=int(v["RAMP"]), run_cycles=int(v["RUN_CYCLES"]),
                              freshness=fresh, tones=tuple(tones[i][1] for i in range(count)))
