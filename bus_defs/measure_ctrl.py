"""Arming a loop measurement over the bus, shared by the flight software and the plant (docs/measure.md).

A measurement is armed SecOC style, like a parameter commit (docs/security.md): the tuner stages
the tones (MEAS_TONE, E2E protected, one per index 0..n−1), then sends MEAS_COMMIT {MEAS_SIGNAL,
TONE_COUNT, RAMP, RUN_CYCLES, FRESHNESS} and MEAS_AUTH {AUTH_MAC} = the 64 most significant bits of
HMAC-SHA-256(key, ``"acldt-measure/1"`` ‖ 0 ‖ FRESHNESS ‖ MEAS_COMMIT bytes 0..3 ‖ each staged
MEAS_TONE's bytes 1..7 without the E2E counter nibble, in index order). :class:`MeasureGate` holds
the staged frames and releases the request only when it is complete, the MAC is right and the
receiver's ``consume(freshness)`` accepts the freshness value (above the last one and within the
window, stored). What the
request means (tones, the run) is each node's business: this module knows only the wire.

Each node answers every MEAS_AUTH that closes a commit (MEAS_ACK from the flight software,
MEAS_PLANT_ACK from the plant) and authenticates its answer (MEAS_ACK_AUTH, MEAS_PLANT_ACK_AUTH:
:func:`answer_mac`), bound to the MEAS_AUTH it answers by that frame's 64-bit MAC — which the tuner
computed over one fresh commit, so an answer is never valid for another request, and an answer to a
forged MEAS_AUTH is never taken for the answer to the genuine one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final

from . import secoc

__all__ = ["ANSWER_DOMAINS", "MAX_RUN_CYCLES", "MEAS_DOMAIN", "MeasureGate", "MeasureRequest", "answer_mac",
           "measure_mac"]

#: The longest measurement run both nodes accept (200 s: the plant's wind-free run is a zero ramp wind
#: of 2 x 100 s, the longest ramp its wind data allow).
MAX_RUN_CYCLES: Final = 20000
#: Domain of the measurement commit's MAC.
MEAS_DOMAIN: Final = b"acldt-measure/1"
#: Bytes of MEAS_COMMIT the MAC covers besides the freshness value (MEAS_SIGNAL … RUN_CYCLES).
_COMMIT_BYTES: Final = 4
#: Domains of the answers' authenticators: one per sender (the flight software's, the plant's).
ANSWER_DOMAINS: Final = {"MEAS_ACK_AUTH": b"acldt-meas-ack/1", "MEAS_PLANT_ACK_AUTH": b"acldt-meas-plant-ack/1"}


def measure_mac(key: bytes, freshness: int, commit: bytes, tones: list[bytes]) -> int:
    """MEAS_AUTH.AUTH_MAC of the MEAS_COMMIT payload ``commit`` and the staged MEAS_TONE payloads."""
    return secoc.mac64(key, MEAS_DOMAIN, freshness, bytes(commit[:_COMMIT_BYTES]),
                       *(secoc.authenticated_bytes(t) for t in tones))


def answer_mac(key: bytes | secoc.KeySource, auth_frame: str, request_mac: int, answer: bytes) -> int:
    """AUTH_MAC of ``auth_frame`` (MEAS_ACK_AUTH, MEAS_PLANT_ACK_AUTH) over the ``answer`` payload
    (MEAS_ACK, MEAS_PLANT_ACK: bytes 1..7 without the E2E counter) to the MEAS_AUTH whose AUTH_MAC
    was ``request_mac`` (its 8 bytes, little endian, after a freshness field of 0: the request's MAC
    is the freshness, unique to the one fresh commit it was made for)."""
    return secoc.mac64(key, ANSWER_DOMAINS[auth_frame], 0, (request_mac & (1 << 64) - 1).to_bytes(8, "little"),
                       secoc.authenticated_bytes(answer))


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
    """Stages MEAS_TONE frames (by index: the last of each) and the last :data:`KEEP` MEAS_COMMITs;
    :meth:`auth` answers a MEAS_AUTH with the request or the DBC reason label of the refusal
    (``INCOMPLETE``, ``NOT_AUTHENTICATED``, ``STALE_FRESHNESS``, in that order; an authentic, fresh
    commit uses its freshness value up).

    The commits are tried newest first, so that a forged MEAS_COMMIT slipped in between the genuine
    one and its MEAS_AUTH cannot hide it. A refused MEAS_AUTH clears nothing (a forged one does not
    cancel the genuine commit whose MEAS_AUTH follows); an authentic commit whose freshness value is
    refused (a replay) is dropped. A released request clears everything staged; the commits held
    and not chosen are counted in :attr:`refused`, like every refusal."""

    #: MEAS_COMMIT payloads kept
    KEEP: Final = 4

    def __init__(self, key: bytes | secoc.KeySource, consume: Callable[[int], bool]) -> None:
        self._key = key  # the key, or a key ring (its current key at each commit)
        self.consume = consume
        self.refused = 0
        self._tones: dict[int, tuple[bytes, Mapping]] = {}
        self._seq = 0
        self._commits: list[tuple[int, bytes, Mapping]] = []  # (arrival number, payload, signals)
        #: the MAC of each commit held (by arrival number) over the tones staged, computed once: a flood
        #: of forged MEAS_AUTHs costs no HMAC after the first; a new tone makes them be computed again
        self._macs: dict[int, int] = {}

    key = property(lambda self: secoc.key_of(self._key), doc="the key now (a key ring's current one)")

    def tone(self, payload: bytes, values: Mapping) -> None:
        self._tones[int(values["TONE_INDEX"])] = (bytes(payload), values)
        self._macs = {}

    def commit(self, payload: bytes, values: Mapping) -> None:
        self._seq += 1
        self._commits.append((self._seq, bytes(payload), values))
        if len(self._commits) > self.KEEP:
            self.refused += len(self._commits) - self.KEEP  # pushed out: never authenticated
            for gone in self._commits[: -self.KEEP]:
                self._macs.pop(gone[0], None)
            del self._commits[: -self.KEEP]

    def clear(self) -> None:
        self._tones, self._commits, self._macs = {}, [], {}

    def auth(self, mac: int) -> MeasureRequest | str | None:
        """The request, a refusal reason, or None for a MEAS_AUTH with no MEAS_COMMIT before it."""
        if not self._commits:
            self.refused += 1
            return None
        tones = self._tones
        reason = None
        for commit in reversed(self._commits):
            seq, payload, v = commit
            count = int(v["TONE_COUNT"])
            if any(i not in tones for i in range(count)):
                reason = reason or "INCOMPLETE"
                continue
            reason = reason or "NOT_AUTHENTICATED"
            fresh = int(v["FRESHNESS"])
            if seq not in self._macs:
                self._macs[seq] = measure_mac(self.key, fresh, payload, [tones[i][0] for i in range(count)])
            if not secoc.mac_equal(mac, self._macs[seq]):
                continue
            self._commits.remove(commit)
            self._macs.pop(seq)
            if not self.consume(fresh):
                self.refused += 1
                return "STALE_FRESHNESS"
            self.refused += len(self._commits)  # held, not chosen
            self.clear()
            return MeasureRequest(signal=int(v["MEAS_SIGNAL"]), ramp=int(v["RAMP"]), run_cycles=int(v["RUN_CYCLES"]),
                                  freshness=fresh, tones=tuple(tones[i][1] for i in range(count)))
        self.refused += 1  # vouches for no commit held: what is staged stays for the genuine MEAS_AUTH
        return reason
