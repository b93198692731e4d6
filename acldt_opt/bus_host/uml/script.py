"""The guest's init script: ``init.sh`` (package data next to this module) with its blanks filled in.

The template's ``@NAME@`` placeholders are replaced by shell-quoted values (or by lines of shell
built from quoted values); every placeholder must be filled, and no value can inject shell code.
"""

from __future__ import annotations

import os
import re
import shlex
import sys
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path

from acldt_opt.bus_host.observe import OBSERVER_RCVBUF
from acldt_opt.bus_host.uml.kernel import SETUP_PATH, UmlKernel

__all__ = ["INIT_TEMPLATE_NAME", "shared_guest_init_script", "init_script", "init_template"]

#: The init script template (package data).
INIT_TEMPLATE_NAME = "init.sh"
_PLACEHOLDER = re.compile(r"@([A-Z_]+)@")


def init_template() -> str:
    """The init script template, as shipped in the package."""
    return resources.files("acldt_opt.bus_host.uml").joinpath(INIT_TEMPLATE_NAME).read_text(encoding="utf-8")


def _q(value: str | os.PathLike[str]) -> str:
    return shlex.quote(os.fspath(value))


def _launch_lines(
    run: str, *, interactive: bool, stderr_line: int | None, term_size: os.terminal_size | None
) -> tuple[str, str, str]:
    """(tty set-up, launch, drain) shell lines for a console or a terminal session."""
    if interactive:
        tty_setup = ""
        if term_size is not None:
            tty_setup = f"stty -F /dev/tty0 rows {term_size.lines} cols {term_size.columns} 2>/dev/null\n"
        err = "2>&0" if stderr_line is None else f"2>/dev/tty{stderr_line}"
        if stderr_line is not None:
            tty_setup += f"stty -F /dev/tty{stderr_line} -opost 2>/dev/null\n"
        return tty_setup, f"setsid -w -c {run} <>/dev/tty0 >&0 {err}", "stty -F /dev/tty0 opost 2>/dev/null"
    tty_setup = "stty -F /dev/tty0 -opost && stty -F /dev/tty1 -opost || fail 'setting up the consoles'\n"
    # stty sets modes with TCSADRAIN: it returns once the console output has been written out.
    return tty_setup, f"{run} </dev/null >/dev/tty0 2>/dev/tty1", "stty -F /dev/tty0 -opost; stty -F /dev/tty1 -opost"


def _fill(values: Mapping[str, str]) -> str:
    template = init_template()
    missing = set(_PLACEHOLDER.findall(template)) - set(values) - {"NAME"}
    if missing:  # pragma: no cover - the template and this module travel together
        raise ValueError(f"{INIT_TEMPLATE_NAME}: no value for {', '.join(sorted(missing))}")
    return _PLACEHOLDER.sub(lambda m: values.get(m.group(1), m.group(0)), template)


def _common(kernel: UmlKernel, channel: str, cwd: str, folder: Path) -> dict[str, str]:
    """The blanks both kinds of guest fill the same way: set-up, modules, the link, the folder."""
    return {
        "SETUP_PATH": SETUP_PATH,
        "PYTHON": _q(sys.executable),
        "FAILED": _q(folder / "setup-failed"),
        "SETUP_LOG": _q(folder / "setup.log"),
        "STATUS": _q(folder / "status"),
        "MODROOT": _q(folder / "modroot"),
        "KERNEL_VERSION": _q(kernel.version),
        "MODULE_NAMES": " ".join(name for name, _ in kernel.modules),
        "INSMODS": "\n".join(
            f"    [ -d /sys/module/{name} ] || insmod {_q(path)} || fail {_q(f'insmod {path}')}"
            for name, path in kernel.modules
        ),
        "CHANNEL": _q(channel),
        "RCVBUF": str(int(OBSERVER_RCVBUF)),
        "FAIL_ADD": _q(f"ip link add dev {channel} type vcan"),
        "FAIL_UP": _q(f"ip link set up {channel}"),
        "CWD": _q(cwd),
        "FAIL_CD": _q(f"cd {cwd}"),
    }


def init_script(
    *,
    kernel: UmlKernel,
    channel: str,
    argv: Sequence[str],
    cwd: str,
    env: Mapping[str, str],
    folder: Path,
    interactive: bool,
    stderr_line: int | None,
    term_size: os.terminal_size | None,
) -> str:
    """The guest's init: set up the bus, run ``argv`` in ``cwd`` with exactly ``env``, report, halt.

    Status, set-up log and failure note are regular files in ``folder`` (FIFOs do not work through
    hostfs); ``folder/modroot`` is the module root ``modprobe -d`` uses.
    """
    assignments = " ".join(_q(f"{k}={v}") for k, v in env.items())
    command = " ".join(_q(a) for a in argv)
    if "=" in argv[0]:  # env(1) would take it for an assignment
        command = "/bin/sh -c 'exec \"$@\"' sh " + command
    tty_setup, launch, drain = _launch_lines(
        f"env -i {assignments} {command}", interactive=interactive, stderr_line=stderr_line, term_size=term_size
    )
    values = _common(kernel, channel, cwd, folder)
    values.update({"TTY_SETUP": tty_setup.rstrip("\n"), "LAUNCH": launch, "DRAIN": drain})
    return _fill(values)


def shared_guest_init_script(*, kernel: UmlKernel, channel: str, folder: Path, state: Path, agent: Path) -> str:
    """The init of the shared guest: set up the bus, run the agent (``agent``, a script
    run with this Python) on the state folder ``state`` until it returns, report, halt.

    The guest's consoles are all ``null``: the agent's output goes to ``state/agent.log``."""
    launch = (f"env -i PATH={_q(SETUP_PATH)} {_q(sys.executable)} -I {_q(agent)} {_q(state)} {_q(channel)}"
              f" </dev/null >>{_q(state / 'agent.log')} 2>&1")
    values = _common(kernel, channel, "/", folder)
    values.update({"TTY_SETUP": "", "LAUNCH": launch, "DRAIN": ""})
    return _fill(values)
