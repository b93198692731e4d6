"""``acldt vcan up|down|status|shell``: the CAN bus (docs/vcan.md).

The command line of :mod:`acldt_opt.bus_host.vcan`; ``python -m acldt_opt.cli vcan ...`` is the same as
``acldt vcan ...``.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import sys
import time

from ..bus_host import observe, uml
from ..bus_host.uml import GuestInfo
from ..bus_host.vcan import (
    VcanError,
    bus_mode,
    duration_text,
    ensure_vcan,
    in_guest,
    link_is_can,
    link_is_up,
    log,
    remove_vcan,
    run_on_vcan,
)

_NO_BENCH = (
    "no shared guest on {channel}: each bus command boots a User-Mode Linux guest of its own "
    "(its own {channel}: two commands do not see each other's frames); `acldt vcan up --channel {channel}` "
    "starts a shared guest that `acldt vcan shell`, `acldt sil` and every other bus command then share"
)


class _UsageError(VcanError):
    """Bad input on the command line (exit status 2)."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="acldt vcan",
        description="The SocketCAN vcan bus: native, or a persistent User-Mode Linux shared guest that commands share.",
    )
    sub = parser.add_subparsers(dest="action", required=True, metavar="{up,down,status,shell}")

    def add(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--channel", default="vcan0", help="vcan interface name (default: vcan0)")
        return p

    add("up", "create the vcan link (natively) or start the shared guest (a User-Mode Linux guest)")
    add("down", "delete the native vcan link, or stop the shared guest")
    add("status", "native or User-Mode Linux, and the shared guest: pid, uptime, heartbeat, jobs")
    shell = add("shell", "a shell (or, after --, one command) on the bus")
    shell.add_argument("-c", dest="command_string", metavar="STRING", help="run STRING with /bin/sh -c")
    shell.add_argument("--timeout", type=float, metavar="SECONDS", help="stop after this many seconds")
    shell.add_argument("--attach", action="store_true",
                       help="only on the shared guest (an error if there is none), never a guest of its own")
    shell.add_argument("command", nargs=argparse.REMAINDER, metavar="-- CMD ...", help="the command to run")
    return parser


def _command_of(argv: list) -> list:
    """The command of a job, without the observer ``acldt vcan shell`` runs it through."""
    if len(argv) > 2 and str(argv[2]) == observe.__file__ and "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv


def _guest_line(info: GuestInfo) -> str:
    if info.state == "absent":
        return _NO_BENCH.format(channel=info.channel)
    head = f"shared guest on {info.channel}: {info.state}"
    facts = [f"guest pid {info.pid}" if info.pid else "", f"up {duration_text(info.uptime_s)}"]
    if info.heartbeat_age_s is not None:
        facts.append(f"heartbeat {info.heartbeat_age_s:.1f} s ago")
    facts.append(f"{len(info.jobs)} job(s) running" if info.state == "up" else "")
    text = f"{head} ({', '.join(f for f in facts if f)}); state {info.folder}"
    for job in info.jobs:
        text += f"\n  job pid {job.get('pid')} (running {duration_text(job.get('running_s'))}):"
        text += " " + " ".join(str(a) for a in _command_of(job.get("argv", [])))[:120]
    if info.state in ("dead", "hung"):
        text += (f"\n  {info.reason}: the next bus command starts a fresh shared guest "
                 f"(`acldt vcan up` does it now, `acldt vcan down` forgets it)")
    return text


def _status(channel: str) -> int:
    kernel = platform.release()
    if bus_mode(channel) == "native":
        where = "inside a User-Mode Linux guest" if in_guest(channel) else f"host kernel {kernel}"
        if link_is_can(channel):
            state = "up" if link_is_up(channel) else "down (`acldt vcan up` raises it)"
            print(f"vcan: native SocketCAN ({where}); {channel} exists and is {state}")
        else:
            print(
                f"vcan: native SocketCAN ({where}); {channel} does not exist yet (`acldt vcan up` creates it)"
            )
        return 0
    guest_kernel = uml.prepare()
    print(
        f"vcan: the host kernel ({kernel}) has no vcan; bus commands run inside a User-Mode Linux guest "
        f"(linux.uml {guest_kernel.version}, modules: {' '.join(name for name, _ in guest_kernel.modules)})"
        + ("; with the XSTATE shim for this CPU's AMX state" if uml.cpu_needs_shim() else "")
    )
    print(_guest_line(uml.SharedGuest(channel).info()))
    return 0


def _up(channel: str) -> int:
    if bus_mode(channel) == "native":
        ensure_vcan(channel)
        print(f"{channel} is up (native SocketCAN, host kernel {platform.release()})")
        return 0
    uml.prepare()
    start = time.monotonic()
    info, started = uml.SharedGuest(channel).up()
    if started:
        print(f"shared guest on {channel} is up: User-Mode Linux guest pid {info.pid} "
              f"(booted in {time.monotonic() - start:.1f} s); state {info.folder}")
    else:
        print(f"shared guest on {channel} is already up: guest pid {info.pid}, up {duration_text(info.uptime_s)}")
    print(f"`acldt vcan shell`, `acldt sil` and every bus command on {channel} now run on this bus, so a second "
          f"terminal sees the same frames (e.g. `acldt vcan shell -- candump -L {channel}`); "
          f"`acldt vcan down` stops it.")
    return 0


def _down(channel: str) -> int:
    if bus_mode(channel) == "native":
        if in_guest(channel):
            print(f"{channel} belongs to this User-Mode Linux guest; it goes away when the guest halts")
        elif remove_vcan(channel):
            print(f"{channel} deleted")
        else:
            print(f"{channel} does not exist; nothing to do")
        return 0
    info = uml.SharedGuest(channel).down()
    if info is None:
        print(f"no shared guest on {channel}; nothing to do")
    else:
        jobs = f"; {len(info.jobs)} running job(s) were stopped" if info.jobs else ""
        print(f"shared guest on {channel} stopped (guest pid {info.pid}, up {duration_text(info.uptime_s)}{jobs})")
    return 0


def _shell(channel: str, command: list[str], command_string: str | None, timeout: float | None,
           attach: bool) -> int:
    if command and command[0] == "--":
        command = command[1:]
    if command_string is not None and command:
        raise _UsageError("give either -c STRING or -- CMD ..., not both")
    if timeout is not None and not timeout > 0:
        raise _UsageError(f"--timeout must be a positive number of seconds, not {timeout:g}")
    if command_string is not None:
        command = ["/bin/sh", "-c", command_string]
    mode = bus_mode(channel)
    if attach and mode == "uml" and not uml.SharedGuest(channel).wanted():
        raise VcanError(f"no shared guest on {channel}: run `acldt vcan up --channel {channel}`")
    if attach and mode == "native" and not (link_is_can(channel) and link_is_up(channel)):
        raise VcanError(f"{channel} does not exist or is down: run `acldt vcan up --channel {channel}`")
    if not command:
        if mode == "uml" and not (os.isatty(0) and os.isatty(1)):
            raise _UsageError(
                "no terminal for an interactive shell in the User-Mode Linux guest; "
                "give a command: acldt vcan shell -- CMD ... (or -c STRING)"
            )
        command = [os.environ.get("SHELL") or "/bin/sh"]
    # run by path (standard library only): at the end it says how many frames the bus carried meanwhile
    observer = [sys.executable, "-I", observe.__file__, "--channel", channel, "--"]
    return run_on_vcan([*observer, *command], channel=channel, timeout=timeout)


def vcan_main(argv: list[str] | None = None) -> int:
    """``acldt vcan up|down|status|shell [--channel NAME]``; returns the exit status.

    ``up``/``down`` create/delete a native link, or (UML fallback) start/stop the channel's
    shared guest; ``status`` says which mode is available and how the shared guest is; ``shell``
    runs a shell, or the command after ``--``, on the bus (the shared guest's, if one is up) and returns
    its status. Exit status 2: bad input; 1: an error the message explains.
    """
    try:
        args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as exc:  # --help or a usage error, already printed by argparse
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    if not logging.getLogger().handlers and not log.handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        try:
            uml.check_channel(args.channel)
        except VcanError as exc:
            raise _UsageError(str(exc)) from None
        if args.action == "status":
            return _status(args.channel)
        if args.action == "up":
            return _up(args.channel)
        if args.action == "down":
            return _down(args.channel)
        return _shell(args.channel, list(args.command), args.command_string, args.timeout, args.attach)
    except VcanError as exc:
        print(f"acldt vcan: error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, _UsageError) else 1
    except KeyboardInterrupt:
        print("acldt vcan: interrupted", file=sys.stderr)
        return 130

