"""Hosting a CAN bus for the SIL bench: what gives the processes a SocketCAN ``vcan`` to talk on.

``bus_defs`` is the bus contract the processes speak (DBC, codec, receive checks, E2E, SecOC); this
package is the machinery around it (docs/vcan.md):

* :mod:`acldt_opt.bus_host.vcan` — a native ``vcan`` link where the host kernel has SocketCAN, else
  a User-Mode Linux guest; :func:`~acldt_opt.bus_host.vcan.run_on_vcan` runs a command where the bus is;
* :mod:`acldt_opt.bus_host.uml` — the User-Mode Linux guest: kernel, shim, init, one-shot guest,
  reaper, and the persistent guest several terminals share (``acldt vcan up``) with its agent and jobs.

It imports nothing of the project but :mod:`acldt_opt.errors`, the file transport
(:mod:`bus_defs.mailbox`, :mod:`bus_defs.atomic`) and where state lives (:mod:`bus_defs.state`;
``tests/test_structure.py``). Its command line is :mod:`acldt_opt.cli.vcan` (``acldt vcan up|down|status|shell``).
"""
