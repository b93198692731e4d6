"""The User-Mode Linux fallback behind :func:`acldt_opt.bus_host.vcan.run_on_vcan`.

Where the host kernel has no SocketCAN, a command that needs a vcan bus runs inside a User-Mode
Linux guest (Debian's ``linux.uml``) whose root is the host's ``/``. Modules:

* :mod:`acldt_opt.bus_host.uml.kernel` — finding ``linux.uml``, its CAN modules and the host tools;
* :mod:`acldt_opt.bus_host.uml.shim` — the AMX XSTATE ``LD_PRELOAD`` shim, built from ``shim.c``;
* :mod:`acldt_opt.bus_host.uml.script` — the guest's init, filled in from ``init.sh``;
* :mod:`acldt_opt.bus_host.uml.guest` — booting the guest, relaying its consoles, its exit status;
* :mod:`acldt_opt.bus_host.uml.shared_guest` — the shared guest: one detached guest per channel, with
  :mod:`acldt_opt.bus_host.uml.agent` (run inside it) executing the jobs of :mod:`acldt_opt.bus_host.uml.jobs`.

``shim.c`` and ``init.sh`` are package data files of this sub-package.
"""

from __future__ import annotations

from acldt_opt.bus_host.uml.guest import DEFAULT_MEM, GUEST_ENV_MARKER, prepare, run_in_guest
from acldt_opt.bus_host.uml.jobs import FolderJob, Job
from acldt_opt.bus_host.uml.kernel import (
    EXIT_TIMEOUT,
    UML_PACKAGE,
    UmlKernel,
    VcanError,
    check_channel,
    check_guest_tools,
    find_uml,
    uml_available,
)
from acldt_opt.bus_host.uml.script import init_script, init_template, shared_guest_init_script
from acldt_opt.bus_host.uml.shared_guest import GuestInfo, SharedGuest, host_root
from acldt_opt.bus_host.uml.shim import cpu_needs_shim, shim_source, xstate_shim

__all__ = [
    "GuestInfo",
    "DEFAULT_MEM",
    "EXIT_TIMEOUT",
    "FolderJob",
    "GUEST_ENV_MARKER",
    "Job",
    "UML_PACKAGE",
    "SharedGuest",
    "UmlKernel",
    "VcanError",
    "shared_guest_init_script",
    "host_root",
    "check_channel",
    "check_guest_tools",
    "cpu_needs_shim",
    "find_uml",
    "init_script",
    "init_template",
    "prepare",
    "run_in_guest",
    "shim_source",
    "uml_available",
    "xstate_shim",
]
