"""Which CAN bus to open, and opening it with python-can.

The transport is configuration only: ``interface`` and ``channel`` (python-can names), from the
command line, else the environment (``ACLDT_CAN_INTERFACE``, ``ACLDT_CAN_CHANNEL``), else the
defaults ``socketcan`` / ``vcan0``. Integration tests and the main job use SocketCAN; in-process unit
tests use python-can's ``virtual`` interface.
"""

from __future__ import annotations

import argparse
import errno
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import can

from .errors import BusOpenError as BusOpenError  # re-exported

__all__ = [
    "DEFAULT_CHANNEL",
    "DEFAULT_INTERFACE",
    "ENV_CHANNEL",
    "ENV_INTERFACE",
    "BusConfig",
    "BusOpenError",
    "add_bus_arguments",
    "enlarge_receive_buffer",
    "open_bus",
]

#: Environment variable naming the python-can interface.
ENV_INTERFACE: Final = "ACLDT_CAN_INTERFACE"
#: Environment variable naming the channel.
ENV_CHANNEL: Final = "ACLDT_CAN_CHANNEL"
DEFAULT_INTERFACE: Final = "socketcan"
DEFAULT_CHANNEL: Final = "vcan0"

_FIX: Final = "run `acldt vcan up` or use the UML fallback"


@dataclass(frozen=True, slots=True)
class BusConfig:
    """Where the bus is.

    :ivar interface: python-can interface name (``socketcan``, ``virtual``, …).
    :ivar channel: channel name (``vcan0``; any name for ``virtual``, which is in-process only).
    :ivar bitrate: nominal bit rate, passed to interfaces that configure hardware; SocketCAN and
        vcan ignore it (a vcan has no bit rate). ``None``: do not pass one.
    """

    interface: str = DEFAULT_INTERFACE
    channel: str = DEFAULT_CHANNEL
    bitrate: int | None = None

    def __post_init__(self) -> None:
        if not self.interface.strip():
            raise ValueError("CAN interface name is empty")
        if not self.channel.strip():
            raise ValueError("CAN channel name is empty")
        if self.bitrate is not None and self.bitrate <= 0:
            raise ValueError(f"CAN bit rate must be positive, got {self.bitrate}")

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> BusConfig:
        """Build from ``ACLDT_CAN_INTERFACE`` / ``ACLDT_CAN_CHANNEL`` (unset or empty: default)."""
        env = os.environ if environ is None else environ
        return cls(
            interface=env.get(ENV_INTERFACE) or DEFAULT_INTERFACE,
            channel=env.get(ENV_CHANNEL) or DEFAULT_CHANNEL,
        )

    @classmethod
    def from_args(cls, args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> BusConfig:
        """Build from options added by :func:`add_bus_arguments`; unset options fall back to the
        environment, then to the defaults."""
        base = cls.from_env(environ)
        interface = getattr(args, "can_interface", None) or base.interface
        channel = getattr(args, "can_channel", None) or base.channel
        return cls(interface=interface, channel=channel, bitrate=base.bitrate)

    def describe(self) -> str:
        """``interface channel`` as a human-readable string, e.g. ``socketcan channel vcan0``."""
        return f"{self.interface} channel {self.channel}"


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--can-interface`` and ``--can-channel`` to a command-line parser."""
    group = parser.add_argument_group("CAN bus")
    group.add_argument(
        "--can-interface",
        metavar="NAME",
        default=None,
        help=f"python-can interface (default: ${ENV_INTERFACE} or {DEFAULT_INTERFACE})",
    )
    group.add_argument(
        "--can-channel",
        metavar="NAME",
        default=None,
        help=f"CAN channel (default: ${ENV_CHANNEL} or {DEFAULT_CHANNEL})",
    )


def _explain(config: BusConfig, exc: BaseException) -> str:
    where = config.describe()
    if isinstance(exc, can.CanInterfaceNotImplementedError):
        return (
            f"{where}: python-can interface {config.interface!r} is not available here ({exc}); "
            f"use socketcan ({_FIX}) or 'virtual' for in-process tests"
        )
    if isinstance(exc, OSError):
        if exc.errno == errno.ENODEV:
            return f"{where} not found: {_FIX}"
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return f"{where} not available: this kernel has no SocketCAN (AF_CAN) support: {_FIX}"
        if exc.errno in (errno.EPERM, errno.EACCES):
            return f"{where}: permission denied ({exc.strerror}): {_FIX}"
        return f"{where} could not be opened: {exc.strerror or exc}: {_FIX}"
    return f"{where} could not be opened: {exc}"


def open_bus(config: BusConfig | None = None, *, receive_own_messages: bool = False) -> can.BusABC:
    """Open the configured bus with python-can.

    :param config: the bus; ``None`` reads :meth:`BusConfig.from_env`.
    :param receive_own_messages: also receive the frames this bus object sends.
    :raises BusOpenError: the interface or channel cannot be opened; the message says why and how to
        fix it (e.g. ``socketcan channel vcan0 not found: run `acldt vcan up` or use the UML
        fallback``).
    """
    cfg = BusConfig.from_env() if config is None else config
    kwargs: dict[str, int] = {} if cfg.bitrate is None else {"bitrate": cfg.bitrate}
    try:
        return can.Bus(
            interface=cfg.interface,
            channel=cfg.channel,
            receive_own_messages=receive_own_messages,
            **kwargs,  # type: ignore[arg-type]
        )
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusOpenError(_explain(cfg, exc)) from exc


def enlarge_receive_buffer(bus: can.BusABC, size: int = 8 << 20) -> bool:
    """Give a SocketCAN bus a large kernel receive buffer (``SO_RCVBUFFORCE`` as root, else
    ``SO_RCVBUF`` up to the system limit), so that a reader busy for a while loses no frame.
    Returns False for buses without a socket (e.g. ``virtual``)."""
    import socket as _socket

    sock = getattr(bus, "socket", None)
    if not isinstance(sock, _socket.socket):
        return False
    try:
        sock.setsockopt(_socket.SOL_SOCKET, getattr(_socket, "SO_RCVBUFFORCE", 33), size)
    except OSError:
        try:
            sock.setsockopt(_socket.SOL_SOCKET, _socket.SO_RCVBUF, size)
        except OSError:
            return False
    return True
