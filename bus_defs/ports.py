"""Input ports: the frames a node receives, each bound to its handler, as a table checked against the DBC.

In the manner of F Prime's ports, a node declares one input port per frame it receives::

    self.ports = InputPorts("FSW", {"SIM_CTRL": self._on_sim_ctrl, ...},
                            ignored={"SIM_MAX_ALPHA": "why this node takes it and does nothing"},
                            gates={"SENSORS_IMU": self._cycle_gate})
    got = self.ports.receive(msg)        # check (Receiver), then dispatch by frame identifier

Construction checks the table against the contract (docs/bus.md BUS-23): every named frame exists
in the DBC and lists ``node`` as a receiver, and every frame the DBC has ``node`` receive is bound
to a handler or listed as ignored with a reason. Dispatch is by CAN identifier (an ``int`` key), not
by comparing names. A frame reaching the node that it has no port for (a DBC frame addressed to
another node; on SocketCAN the kernel filter keeps those out) is counted in :attr:`InputPorts.unhandled`
and changes nothing; an identifier not in the DBC is the receiver's ``UNKNOWN_ID`` fault (FAULTS_<node>).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Final

import can

from .database import frame_id, frame_names, load_db, message
from .receive import CycleGate, FrameCheck, Received, Receiver

__all__ = ["Handler", "InputPorts", "PortError", "dbc_receives"]

#: A port's handler: called with an accepted frame (``values`` set).
Handler = Callable[[Received], None]


class PortError(ValueError):
    """A port table that does not match the DBC."""


def dbc_receives(node: str) -> frozenset[str]:
    """The frames the DBC lists ``node`` as a receiver of."""
    nodes = {n.name for n in load_db().nodes}
    if node not in nodes:
        raise PortError(f"unknown node {node!r}; nodes: {', '.join(sorted(nodes))}")
    return frozenset(n for n in frame_names() if node in message(n).receivers)


class InputPorts:
    """The input ports of DBC node ``node``: ``handlers`` (frame name → handler), ``ignored`` (frame
    name → the reason the node takes it and does nothing), ``gates`` (frame name → the cycle gate
    of :meth:`bus_defs.receive.Receiver.check`, for a port that has one).

    :param receiver: the :class:`~bus_defs.receive.Receiver` that checks the frames (default: one for
        ``node``; the tuner passes its watch-all ``Receiver(None)``).
    :raises PortError: a frame not in the DBC, one the DBC does not have ``node`` receive, one bound
        twice, or a frame the DBC has ``node`` receive with neither a handler nor a reason.
    """

    def __init__(self, node: str, handlers: Mapping[str, Handler], *, ignored: Mapping[str, str] | None = None,
                 gates: Mapping[str, CycleGate] | None = None, receiver: Receiver | None = None) -> None:
        ignored = dict(ignored or {})
        gates = dict(gates or {})
        receives = dbc_receives(node)
        known = set(frame_names())
        for what, names in (("handled", handlers), ("ignored", ignored), ("gated", gates)):
            if unknown := sorted(set(names) - known):
                raise PortError(f"{node}: {what} frame(s) not in the DBC: {', '.join(unknown)}")
            if foreign := sorted(set(names) - receives):
                raise PortError(f"{node}: {what} frame(s) the DBC does not have {node} receive: {', '.join(foreign)}")
        if both := sorted(set(handlers) & set(ignored)):
            raise PortError(f"{node}: frame(s) both handled and ignored: {', '.join(both)}")
        if ungated := sorted(set(gates) - set(handlers)):
            raise PortError(f"{node}: gate(s) without a handler: {', '.join(ungated)}")
        if missing := sorted(receives - set(handlers) - set(ignored)):
            raise PortError(f"{node}: the DBC has {node} receive {', '.join(missing)}: no handler, not ignored")
        if blank := sorted(n for n, why in ignored.items() if not str(why).strip()):
            raise PortError(f"{node}: ignored frame(s) without a reason: {', '.join(blank)}")
        self.node = node
        self.rx = receiver if receiver is not None else Receiver(node)
        #: frame identifier → handler (an ignored frame's is a no-op)
        self.table: Final[dict[int, Handler]] = {frame_id(n): h for n, h in handlers.items()}
        self.table.update({frame_id(n): _ignore for n in ignored})
        self.gates: Final[dict[int, CycleGate]] = {frame_id(n): g for n, g in gates.items()}
        self.handled: Final = frozenset(handlers)
        self.ignored: Final = dict(ignored)
        #: frames that reached the node with no port: counted, nothing else happens
        self.unhandled = 0

    def receive(self, msg: can.Message) -> Received:
        """Check one frame (with its port's gate) and dispatch it; return the check's result."""
        fid = msg.arbitration_id
        got = self.rx.check(msg, None if msg.is_extended_id else self.gates.get(fid))
        if got.accepted and got.values is not None:
            self.dispatch(got)
        elif got.status is FrameCheck.IGNORED and got.name is not None and got.frame_id not in self.table:
            self.unhandled += 1  # a DBC frame addressed to another node
        return got

    def dispatch(self, got: Received) -> bool:
        """Hand an accepted frame to its port's handler; False (counted) when it has no port."""
        handler = self.table.get(got.frame_id)
        if handler is None:
            self.unhandled += 1
            return False
        handler(got)
        return True


def _ignore(got: Received) -> None:
    """The port of a frame the node receives and deliberately does nothing with."""
