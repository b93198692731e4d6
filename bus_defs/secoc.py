"""Bus security shared by the nodes, pure: the bench key file, 64-bit MACs, persisted freshness.

The bench key is a per-bench secret in a file outside the repository (:func:`default_key_path`),
made by ``acldt key init`` (:func:`init_key`, mode 0600); :data:`BENCH_KEY` is public and accepted
only on request (:func:`resolve_key`, ``--insecure-bench-key``). :func:`mac64` is the
authenticator of every authenticated message (AUTOSAR SecOC style: HMAC-SHA-256 over a domain,
the freshness value and the data, truncated to 64 bits). :class:`LastFreshness` keeps a receiver's
last accepted freshness value across restarts. docs/security.md.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Final, Protocol

from .errors import BusDefsError
from .freshness import FRESHNESS_MAX, CounterStore

__all__ = ["BENCH_KEY", "CTRL_DOMAIN", "ENV_KEY_FILE", "KEY_BYTES", "MAC_BITS", "RESULT_DOMAIN", "BenchKeyError",
           "CommandGate", "KeySource", "LastFreshness", "ResultCheck", "authenticated_bytes", "ctrl_mac",
           "default_key_path", "init_key", "key_of", "load_key", "load_keys", "mac64", "mac_equal", "resolve_key",
           "result_mac"]

#: Width of every MAC on the bus.
MAC_BITS: Final = 64

#: Environment variable naming the bench key file (default :func:`default_key_path`).
ENV_KEY_FILE: Final = "ACLDT_BENCH_KEY"
#: The published bench key: not a secret. Accepted only with ``--insecure-bench-key``.
BENCH_KEY: Final = b"acldt-sil bench key (placeholder, not a secret)"
#: Random bytes of a key made by :func:`init_key`.
KEY_BYTES: Final = 32


class BenchKeyError(BusDefsError, ValueError):
    """No usable bench key (missing, unreadable, too open, or the public one)."""


class KeySource(Protocol):
    """Anything with a :attr:`current` key (:class:`bus_defs.keyring.KeyRing`)."""

    @property
    def current(self) -> bytes: ...


def default_key_path(environ: Mapping[str, str] | None = None) -> Path:
    """``$ACLDT_BENCH_KEY`` if set, else ``$XDG_CONFIG_HOME/acldt/bench.key`` (``~/.config/...``)."""
    env = os.environ if environ is None else environ
    if env.get(ENV_KEY_FILE):
        return Path(env[ENV_KEY_FILE])
    base = Path(env["XDG_CONFIG_HOME"]) if env.get("XDG_CONFIG_HOME") else Path.home() / ".config"
    return base / "acldt" / "bench.key"


def init_key(path: Path, *, exist_ok: bool = False) -> bool:
    """Write a new random key (hex text) to ``path`` with mode 0600; True if one was written.

    An existing file is never overwritten: :class:`BenchKeyError`, or (``exist_ok``) False after checking
    that it is a usable key."""
    path = Path(path)
    if path.exists():
        if not exist_ok:
            raise BenchKeyError(f"{path} exists; `acldt key rotate` replaces it by a new bench key (the running "
                            "nodes take it at their next RESET)")
        load_key(path)
        return False
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(KEY_BYTES) + "\n")
    os.chmod(path, 0o600)
    return True


def load_key(path: Path) -> bytes:
    """The newest key in ``path`` (its first line): refused if missing, readable by group or others,
    short, or public (:func:`load_keys`)."""
    return load_keys(path)[0]


def load_keys(path: Path) -> tuple[bytes, ...]:
    """Every key in ``path``, newest first: one hex key a line (``acldt key rotate`` keeps the
    previous key as the second line, docs/security.md). Refused if missing, readable by group or
    others, or if any line is not hex, is short or is the public key. No message names a key."""
    path = Path(path)
    try:
        st = path.stat()
        text = path.read_bytes()
    except FileNotFoundError:
        raise BenchKeyError(f"no bench key at {path}: create one with `acldt key init` "
                        f"(or name another file with ${ENV_KEY_FILE})") from None
    except OSError as exc:
        raise BenchKeyError(f"bench key {path} cannot be read: {exc.strerror or type(exc).__name__}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise BenchKeyError(f"bench key {path} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}): "
                        f"`chmod 600 {path}`")
    lines = [line.strip() for line in text.split(b"\n") if line.strip()]
    if not lines:
        raise BenchKeyError(f"bench key {path} is empty (make one with `acldt key init`)")
    keys = []
    for n, line in enumerate(lines, 1):
        try:
            key = bytes.fromhex(line.decode("ascii"))
        except ValueError:  # UnicodeDecodeError included; neither message is shown (it quotes the text)
            raise BenchKeyError(f"bench key {path}: line {n} is not hex text "
                                "(make one with `acldt key init`)") from None
        if len(key) < 16:
            raise BenchKeyError(f"bench key {path}: line {n} has {len(key)} bytes; at least 16 are needed")
        if hmac.compare_digest(key, BENCH_KEY):
            raise BenchKeyError(f"bench key {path}: line {n} is the published default key")
        keys.append(key)
    return tuple(keys)


def key_of(source: bytes | KeySource) -> bytes:
    """The key to use now of ``source``: the key itself, or a key ring's current key
    (:class:`bus_defs.keyring.KeyRing`), read at each use so that an adopted key is used at once."""
    return source if isinstance(source, bytes | bytearray) else source.current


def resolve_key(path: Path | None, *, insecure: bool) -> bytes:
    """The flight software's key: the public :data:`BENCH_KEY` only when ``insecure``, else the
    key file (``path`` or :func:`default_key_path`)."""
    if insecure:
        return BENCH_KEY
    return load_key(path if path is not None else default_key_path())


def mac64(key: bytes, domain: bytes, freshness: int, *data: bytes) -> int:
    """The 64 most significant bits of HMAC-SHA-256(key, domain ‖ 0 ‖ freshness (4 bytes LE) ‖ data…)."""
    message = domain + b"\0" + (freshness & 0xFFFFFFFF).to_bytes(4, "little") + b"".join(data)
    return int.from_bytes(hmac.new(key, message, hashlib.sha256).digest()[: MAC_BITS // 8], "big")


def mac_equal(a: int, b: int) -> bool:
    """Constant-time comparison of two 64-bit MACs (any out-of-range value is unequal)."""
    if not (0 <= a < 1 << MAC_BITS and 0 <= b < 1 << MAC_BITS):
        return False
    return hmac.compare_digest(a.to_bytes(8, "big"), b.to_bytes(8, "big"))


class LastFreshness:
    """A receiver's last accepted freshness value, in a JSON file (``None``: memory only), written
    atomically before the message it belongs to is acted on (:class:`bus_defs.freshness.CounterStore`)."""

    def __init__(self, path: Path | None) -> None:
        self.store = CounterStore(path, {"freshness": FRESHNESS_MAX}, _freshness_file_damaged)
        self.path = self.store.path
        self.value = self.store.load()["freshness"]

    def accept(self, freshness: int) -> bool:
        """True (and stored) if ``freshness`` is above the last accepted value."""
        if not self.value < freshness <= FRESHNESS_MAX:
            return False
        self.store.store({"freshness": freshness})
        self.value = freshness
        return True


def _freshness_file_damaged(path: Path, why: str) -> BenchKeyError:
    return BenchKeyError(f"freshness file {path} {why}; restore it, or remove it together with re-keying the bench")


#: Domains of the control messages' MACs.
CTRL_DOMAIN: Final = b"acldt-sim-ctrl/1"
RESULT_DOMAIN: Final = b"acldt-sim-result/1"


def authenticated_bytes(payload: bytes) -> bytes:
    """What a MAC covers of an E2E-protected frame: bytes 1..7 with the E2E counter nibble zeroed
    (the CRC and the counter are E2E's, re-stamped freely; everything else is covered)."""
    return bytes([payload[1] & 0xF0]) + bytes(payload[2:8])


def ctrl_mac(key: bytes, freshness: int, sim_ctrl: bytes) -> int:
    """SIM_CTRL_AUTH.AUTH_MAC of the SIM_CTRL payload ``sim_ctrl`` sent with ``freshness``."""
    return mac64(key, CTRL_DOMAIN, freshness, authenticated_bytes(sim_ctrl))


def result_mac(key: bytes, start_freshness: int, max_alpha: bytes, sim_result: bytes) -> int:
    """SIM_RESULT_AUTH.AUTH_MAC of a result, bound to the run by its START's freshness value."""
    return mac64(key, RESULT_DOMAIN, start_freshness, bytes(max_alpha), authenticated_bytes(sim_result))


class CommandGate:
    """Holds a SIM_CTRL until its SIM_CTRL_FV and SIM_CTRL_AUTH have arrived; releases it only when
    the MAC is right and ``consume(freshness)`` accepts the freshness value (above the last one,
    stored). Anything out of order, forged or replayed is counted in :attr:`refused`, never acted on.

    ``keys``: the key, or a callable giving the keys to try for a command's signals (a node's key
    ring: :func:`bus_defs.keyring.command_keys`); :attr:`last_key` is the one the last released
    command was authenticated with.
    """

    def __init__(self, keys: bytes | Callable[[Mapping], Iterable[bytes]], consume: Callable[[int], bool]) -> None:
        self.keys = (lambda _values, key=bytes(keys): (key,)) if isinstance(keys, bytes | bytearray) else keys
        self.consume = consume
        self.last_key: bytes | None = None
        self.refused = 0
        #: the freshness value of the last command released (a run's START binds its result to it)
        self.last_released = 0
        self._ctrl: tuple[bytes, Mapping] | None = None
        self._fv: int | None = None

    def ctrl(self, payload: bytes, values: Mapping) -> None:
        if self._ctrl is not None:
            self.refused += 1  # the previous one never got its authenticator
        self._ctrl, self._fv = (bytes(payload), values), None

    def freshness(self, value: int) -> None:
        if self._ctrl is None or self._fv is not None:
            self.refused += 1
            self._ctrl, self._fv = None, None
            return
        self._fv = value

    def auth(self, mac: int) -> Mapping | None:
        """The command's signals when authentic and fresh, else None (counted)."""
        ctrl, fv = self._ctrl, self._fv
        self._ctrl, self._fv = None, None
        key = None if ctrl is None or fv is None else next(
            (k for k in self.keys(ctrl[1]) if mac_equal(mac, ctrl_mac(k, fv, ctrl[0]))), None)
        if ctrl is None or fv is None or key is None or not self.consume(fv):
            self.refused += 1
            return None
        self.last_released, self.last_key = fv, key
        return ctrl[1]


class ResultCheck:
    """Collects the last few SIM_MAX_ALPHA and SIM_RESULT payloads; :meth:`auth` finds the pair a
    SIM_RESULT_AUTH vouches for (so that a forged frame slipped in between cannot hide the genuine
    result), bound to the run by ``start_freshness``."""

    KEEP: Final = 4
    key = property(lambda self: key_of(self._key), doc="the key now (a key ring's current one)")

    def __init__(self, key: bytes | KeySource) -> None:
        self._key = key
        self.refused = 0
        self._alpha: list[bytes] = []
        self._result: list[bytes] = []

    def add(self, name: str, payload: bytes) -> None:
        store = self._alpha if name == "SIM_MAX_ALPHA" else self._result
        store.append(bytes(payload))
        del store[: -self.KEEP]

    def auth(self, mac: int, start_freshness: int) -> tuple[bytes, bytes] | None:
        """(SIM_MAX_ALPHA payload, SIM_RESULT payload) authenticated by ``mac``, or None (counted)."""
        for result in reversed(self._result):
            for alpha in reversed(self._alpha):
                if mac_equal(mac, result_mac(self.key, start_freshness, alpha, result)):
                    self._alpha, self._result = [], []
                    return alpha, result
        self.refused += 1
        return None
