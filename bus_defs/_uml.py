"""User-Mode Linux guest launcher: the internals behind :func:`bus_defs.vcan.run_on_vcan`.

A command that needs a SocketCAN ``vcan`` bus on a host kernel without CAN runs inside a
User-Mode Linux (UML) guest: Debian's ``linux.uml`` kernel, run as an ordinary process, whose
root file system is the host's ``/`` (``hostfs``). The guest's init is a shell script written
by :func:`_init_script` into a private temporary folder; it mounts the guest's own ``/proc``,
``/sys``, ``/dev/pts`` and ``/dev/shm`` (guest-only mounts: the host's mount table is never
touched), loads the CAN modules (one ``modprobe``, ``insmod`` as a fallback), creates the vcan
link, runs the command with exactly the caller's environment and working folder, writes its exit
status to a regular file on hostfs (FIFOs do not work through hostfs), syncs and halts.
``linux.uml`` itself always exits 0, so that file is how the status comes back.

The guest's consoles carry the command's output back: ``con0`` (``/dev/tty0``) is the command's
stdout, ``con1`` (``/dev/tty1``) its stderr; both go to pipes that this module relays to the
caller's file descriptors 1 and 2. When the caller sits at a terminal (stdin and stdout are
TTYs) the terminal itself is handed to the guest instead, so an interactive shell works.

On hosts whose CPUs have AMX, every guest process dies at its first context switch
("userspace - ptrace set fp regs failed, errno = 14"): UML 6.1 restores a task's FPU state with
a 2696-byte XSTATE buffer, and the host kernel rejects anything shorter than its own XSAVE size
(11008 bytes with AMX tile data). A small ``LD_PRELOAD`` shim for ``linux.uml``
(:data:`_SHIM_SOURCE`, compiled once with the system C compiler and cached) pads those calls.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import os
import re
import secrets
import select
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import termios
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

UML_PACKAGE = "user-mode-linux"
"""The Debian/Ubuntu package that provides ``/usr/bin/linux.uml`` and its modules."""

UML_MODULE_ROOT = Path("/usr/lib/uml/modules")

#: Modules loaded into the guest, in dependency order: (name, path under kernel/, required).
_MODULES: tuple[tuple[str, str, bool], ...] = (
    ("can", "net/can/can.ko", True),
    ("can_raw", "net/can/can-raw.ko", True),
    ("can_bcm", "net/can/can-bcm.ko", False),  # python-can's send_periodic on socketcan
    ("can_dev", "drivers/net/can/dev/can-dev.ko", True),
    ("vcan", "drivers/net/can/vcan.ko", True),
    ("can_gw", "net/can/can-gw.ko", False),  # cangw
)

#: Guest memory (``mem=``); override with the ``BUS_DEFS_UML_MEM`` environment variable.
DEFAULT_MEM = "1024M"

#: Exit status when the command did not finish within its timeout (as coreutils ``timeout``).
EXIT_TIMEOUT = 124

#: After the guest has written the exit status, how long it may take to halt before it is killed.
_HALT_GRACE_S = 10.0

#: Marker exported into the guest's environment: the bus already exists, do not re-launch.
GUEST_ENV_MARKER = "BUS_DEFS_VCAN_GUEST"

_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")
_ENV_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_SETUP_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


class VcanError(RuntimeError):
    """A vcan bus cannot be provided here; the message says what to do about it."""


@dataclass(frozen=True)
class UmlKernel:
    """An installed User-Mode Linux kernel and the CAN modules the guest loads."""

    binary: Path
    version: str
    module_dir: Path
    modules: tuple[tuple[str, Path], ...]  # (name, file) in load order


# --------------------------------------------------------------------------------------------
# Discovery
# --------------------------------------------------------------------------------------------


def _find_binary() -> Path | None:
    found = shutil.which("linux.uml")
    if found:
        return Path(found)
    default = Path("/usr/bin/linux.uml")
    return default if default.is_file() and os.access(default, os.X_OK) else None


@functools.cache
def _kernel_version(binary: Path) -> str:
    try:
        out = subprocess.run(
            [str(binary), "--version"],
            check=False,
            capture_output=True,
            text=True,
            timeout=20,
            stdin=subprocess.DEVNULL,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        out = ""
    if re.fullmatch(r"\d+\.\d+\S*", out):
        return out
    versions = sorted(p.name for p in UML_MODULE_ROOT.glob("*") if p.is_dir())
    if len(versions) == 1:
        return versions[0]
    raise VcanError(f"cannot tell the version of {binary} (`{binary} --version` printed {out!r})")


def find_uml() -> UmlKernel:
    """Locate ``linux.uml`` and its CAN modules, or raise :class:`VcanError` saying what to install."""
    binary = _find_binary()
    if binary is None:
        raise VcanError(
            "the host kernel has no vcan and User-Mode Linux, the fallback, is not installed: "
            f"install the Debian package '{UML_PACKAGE}' (sudo apt-get install {UML_PACKAGE})"
        )
    version = _kernel_version(binary)
    tree = UML_MODULE_ROOT / version / "kernel"
    modules: list[tuple[str, Path]] = []
    for name, rel, required in _MODULES:
        candidates = sorted((tree / rel).parent.glob(Path(rel).name + "*"))
        if candidates:
            modules.append((name, candidates[0]))
        elif required:
            raise VcanError(
                f"the User-Mode Linux module {name} is missing (looked for {tree / rel}): "
                f"reinstall the package '{UML_PACKAGE}' for kernel {version}"
            )
    return UmlKernel(binary=binary, version=version, module_dir=tree.parent, modules=tuple(modules))


def uml_available() -> bool:
    """True if ``linux.uml`` and the CAN modules are installed (it does not boot a guest)."""
    try:
        find_uml()
    except VcanError:
        return False
    return True


def check_channel(channel: str) -> None:
    """Raise :class:`VcanError` unless ``channel`` is a valid network interface name."""
    if not isinstance(channel, str) or not _CHANNEL_RE.fullmatch(channel):
        raise VcanError(
            f"invalid channel name {channel!r}: use 1-15 characters from letters, digits, '_', '.', '-' "
            "(e.g. vcan0)"
        )


# --------------------------------------------------------------------------------------------
# The XSTATE shim (see the module docstring)
# --------------------------------------------------------------------------------------------

_SHIM_SOURCE = r"""
/* LD_PRELOAD shim for linux.uml (bus_defs): full-size XSTATE buffers for PTRACE_SETREGSET.
 *
 * UML 6.1 saves and restores each guest task's FPU state with PTRACE_{GET,SET}REGSET
 * (NT_X86_XSTATE) and a fixed 2696-byte buffer: x87, SSE, AVX, AVX-512 and PKRU. On a host
 * with AMX the XSAVE area is larger (11008 bytes with the 8 KiB tile data). A short GETREGSET
 * is allowed (the kernel truncates), but SETREGSET demands exactly the full size and fails
 * with EFAULT, so every guest process dies at its first context switch.
 *
 * This shim pads such a SETREGSET to the full size: the task's state as UML knows it, with the
 * components that lie beyond UML's buffer (AMX) marked as being in their init state in the
 * XSAVE header. Guest processes cannot use those components anyway: they need
 * arch_prctl(ARCH_REQ_XCOMP_PERM), which UML does not implement. Full-size calls, and
 * everything else, pass straight through. */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <elf.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

typedef long (*ptrace_fn)(int, pid_t, void *, void *);
static ptrace_fn real_ptrace;
static int probed;
static size_t full_size;      /* the host's XSTATE regset size; 0 = unknown, pass through */
static uint64_t comp_end[32]; /* end offset of each XSAVE component in the standard format */
static unsigned char *padded;

static long call_real(int req, pid_t pid, void *addr, void *data) {
    if (!real_ptrace) real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return real_ptrace(req, pid, addr, data);
}

static void probe(pid_t pid) {
    static unsigned char buf[1 << 16];
    struct iovec iov = { buf, sizeof buf };
    probed = 1;
    if (call_real(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, &iov) != 0) return;
    if (!(padded = malloc(iov.iov_len))) return;
    full_size = iov.iov_len;
    comp_end[0] = comp_end[1] = 512; /* x87 and SSE live in the legacy area */
    for (unsigned i = 2; i < 32; i++) {
        unsigned a = 0, b = 0, c = 0, d = 0;
        __cpuid_count(0xd, i, a, b, c, d);
        comp_end[i] = a ? (uint64_t)b + a : 0;
    }
}

long ptrace(enum __ptrace_request request, ...) {
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);
    if ((int)request == PTRACE_SETREGSET && (uintptr_t)addr == NT_X86_XSTATE && data) {
        struct iovec *user = data;
        if (!probed) probe(pid);
        size_t len = user->iov_len;
        if (full_size && len >= 576 && len < full_size) {
            uint64_t within = 0, bv;
            for (unsigned i = 0; i < 32; i++)
                if (comp_end[i] && comp_end[i] <= len) within |= 1ull << i;
            memset(padded, 0, full_size);
            memcpy(padded, user->iov_base, len);
            memcpy(&bv, padded + 512, 8);
            bv &= within; /* components beyond UML's buffer: init state */
            memcpy(padded + 512, &bv, 8);
            struct iovec iov = { padded, full_size };
            return call_real(PTRACE_SETREGSET, pid, addr, &iov);
        }
    }
    return call_real((int)request, pid, addr, data);
}
"""

#: /proc/cpuinfo flags of XSAVE components beyond UML 6.1's 2696-byte buffer.
_CPU_FLAGS_NEEDING_SHIM = frozenset({"amx_tile"})

#: Why the shim could not be built (for error messages), if it could not.
_shim_problem: str | None = None


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "bus_defs"


def _private_folder(folder: Path) -> bool:
    """True if ``folder`` exists, is ours and nobody else may write in it (we load code from it)."""
    try:
        st = folder.lstat()
    except OSError:
        return False
    return folder.is_dir() and not folder.is_symlink() and st.st_uid == os.getuid() and not st.st_mode & 0o022


def _shim_folders() -> Iterator[Path]:
    """Cache folders for the compiled shim, made private; the per-user one first."""
    for folder in (_cache_dir(), Path(tempfile.gettempdir()) / f"bus_defs-{os.getuid()}"):
        with contextlib.suppress(OSError):
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        if _private_folder(folder):
            yield folder


def _build_shim(target: Path) -> None:
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        raise VcanError("no C compiler (cc or gcc) found")
    with tempfile.TemporaryDirectory(dir=target.parent) as work:
        src, out = Path(work) / "shim.c", Path(work) / "shim.so"
        src.write_text(_SHIM_SOURCE)
        proc = subprocess.run(
            [compiler, "-O2", "-shared", "-fPIC", "-o", str(out), str(src), "-ldl"],
            check=False,
            capture_output=True,
            text=True,
            timeout=120,
        )
        if proc.returncode != 0:
            raise VcanError(f"compiling it failed:\n{proc.stderr.strip()}")
        os.replace(out, target)  # atomic: concurrent builders race harmlessly


def cpu_needs_shim() -> bool:
    """True if this CPU has XSAVE state (AMX) that UML 6.1 cannot restore without the shim."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("flags"):
            return bool(_CPU_FLAGS_NEEDING_SHIM & set(line.split(":", 1)[1].split()))
    return False


@functools.cache
def xstate_shim() -> Path | None:
    """Path of the compiled XSTATE shim (built once per source version and cached), or None.

    The shim is harmless where it is not needed, so it is used whenever it can be built. When it
    cannot (no C compiler), None is returned and :data:`_shim_problem` says why; a guest that
    then dies of the XSTATE problem is reported with that reason by :func:`run_in_guest`.
    """
    global _shim_problem
    name = f"uml-xstate-shim-{hashlib.sha256(_SHIM_SOURCE.encode()).hexdigest()[:16]}.so"
    problem = "no private cache folder could be created"
    for folder in _shim_folders():
        target = folder / name
        if target.is_file():
            return target
        try:
            _build_shim(target)
            return target
        except (OSError, subprocess.SubprocessError, VcanError) as exc:
            problem = str(exc)
    _shim_problem = problem
    return None


def _shim_missing_message() -> str:
    return (
        "this CPU has AMX, whose register state is too large for the User-Mode Linux 6.1 kernel; "
        f"bus_defs pads it with a small shim for linux.uml, but could not build it "
        f"({_shim_problem or 'unknown reason'}). Install a C compiler: sudo apt-get install gcc libc6-dev"
    )


_GUEST_TOOLS = {
    "ip": "iproute2",
    "modprobe": "kmod",
    "insmod": "kmod",
    "stty": "coreutils",
    "env": "coreutils",
    "setsid": "util-linux",
}


def check_guest_tools() -> None:
    """Raise :class:`VcanError` naming the package if a tool the guest's init uses is missing."""
    for tool, package in _GUEST_TOOLS.items():
        if shutil.which(tool, path=_SETUP_PATH) is None:
            raise VcanError(
                f"the User-Mode Linux guest needs '{tool}' from the host: "
                f"install the package {package} (sudo apt-get install {package})"
            )


# --------------------------------------------------------------------------------------------
# The guest
# --------------------------------------------------------------------------------------------


def _q(value: str | os.PathLike[str]) -> str:
    return shlex.quote(os.fspath(value))


def _init_script(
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
    """The guest's init: set up the bus, run ``argv`` in ``cwd`` with exactly ``env``, report, halt."""
    status, setup_log, failed = folder / "status", folder / "setup.log", folder / "setup-failed"
    names = " ".join(name for name, _ in kernel.modules)
    insmods = "\n".join(
        f"    [ -d /sys/module/{name} ] || insmod {_q(path)} || fail {_q(f'insmod {path}')}"
        for name, path in kernel.modules
    )
    assignments = " ".join(_q(f"{k}={v}") for k, v in env.items())
    command = " ".join(_q(a) for a in argv)
    if "=" in argv[0]:  # env(1) would take it for an assignment
        command = "/bin/sh -c 'exec \"$@\"' sh " + command
    run = f"env -i {assignments} {command}"
    if interactive:
        tty_setup = ""
        if term_size is not None:
            tty_setup = f"stty -F /dev/tty0 rows {term_size.lines} cols {term_size.columns} 2>/dev/null\n"
        err = "2>&0" if stderr_line is None else f"2>/dev/tty{stderr_line}"
        if stderr_line is not None:
            tty_setup += f"stty -F /dev/tty{stderr_line} -opost 2>/dev/null\n"
        launch = f"setsid -w -c {run} <>/dev/tty0 >&0 {err}"
        drain = "stty -F /dev/tty0 opost 2>/dev/null"
    else:
        tty_setup = "stty -F /dev/tty0 -opost && stty -F /dev/tty1 -opost || fail 'setting up the consoles'\n"
        launch = f"{run} </dev/null >/dev/tty0 2>/dev/tty1"
        # stty sets modes with TCSADRAIN: it returns once the console output has been written out.
        drain = "stty -F /dev/tty0 -opost; stty -F /dev/tty1 -opost"
    return f"""#!/bin/sh
# bus_defs: init of a User-Mode Linux guest with a vcan bus (generated; deleted after the run).
PATH={_SETUP_PATH}
export PATH
halt_now() {{
    sync
    halt -f >/dev/null 2>&1 || poweroff -f >/dev/null 2>&1 ||
        {_q(sys.executable)} -c 'import ctypes; ctypes.CDLL(None).reboot(0x4321FEDC)' >/dev/null 2>&1 ||
        echo o >/proc/sysrq-trigger
    while :; do sleep 60; done
}}
fail() {{
    echo "$1" >{_q(failed)}
    halt_now
}}
exec >>{_q(setup_log)} 2>&1
mount -t proc proc /proc || fail 'mounting /proc'
mount -t sysfs sysfs /sys || fail 'mounting /sys'
# /dev is the guest's own devtmpfs; only then may we add mount points under it.
devtmpfs=
while read -r fs dir _; do [ "$fs $dir" = "devtmpfs /dev" ] && devtmpfs=yes; done </proc/mounts
if [ -n "$devtmpfs" ] || mount -t devtmpfs devtmpfs /dev; then
    mkdir -p /dev/pts /dev/shm
    mount -t devpts -o ptmxmode=0666 devpts /dev/pts
    mount -t tmpfs -o mode=1777 tmpfs /dev/shm
else
    fail 'mounting the guest /dev'
fi
{tty_setup}# One modprobe (module root: a symlink farm in our folder) is much faster than six insmods.
if ! modprobe -q -d {_q(folder / "modroot")} -S {_q(kernel.version)} -a {names}; then
{insmods}
fi
ip link set lo up
ip link add dev {_q(channel)} type vcan || fail 'ip link add dev {channel} type vcan'
ip link set up {_q(channel)} || fail 'ip link set up {channel}'
cd {_q(cwd)} || fail {_q(f"cd {cwd}")}
{launch}
rc=$?
{drain}
echo "$rc" >{_q(status)}
halt_now
"""


def _guest_tmpdir_for_uml(folder: Path) -> str:
    """Where linux.uml keeps its (deleted-on-create) memory file: tmpfs if possible."""
    try:
        for line in Path("/proc/mounts").read_text().splitlines():
            parts = line.split()
            if (
                len(parts) >= 4
                and parts[1:3] == ["/dev/shm", "tmpfs"]
                and "noexec" not in parts[3].split(",")
                and os.access("/dev/shm", os.W_OK | os.X_OK)
            ):
                return "/dev/shm"
    except OSError:
        pass
    return str(folder)


def _relay(src: int, dst: int) -> None:
    """Copy everything from pipe ``src`` to ``dst`` until EOF."""
    try:
        while True:
            data = os.read(src, 65536)
            if not data:
                return
            view = memoryview(data)
            while view:
                try:
                    written = os.write(dst, view)
                except BlockingIOError:
                    time.sleep(0.005)
                    continue
                except OSError:
                    return  # the caller closed its output: drop the rest
                view = view[written:]
    finally:
        os.close(src)


class _Signalled(BaseException):
    """SIGTERM or SIGHUP arrived while a guest was running."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def _terminating_signals_raise() -> Iterator[None]:
    """While the guest runs, turn SIGTERM/SIGHUP into :class:`_Signalled` so the guest is cleaned up."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: object) -> None:
        raise _Signalled(signum)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextlib.contextmanager
def _terminal_restored(fds: Sequence[int]) -> Iterator[None]:
    """UML puts its console fds in raw, non-blocking mode; give the caller its terminal back."""
    saved_attrs: dict[int, list[Any]] = {}
    saved_flags: dict[int, int] = {}
    for fd in fds:
        with contextlib.suppress(OSError):
            saved_flags[fd] = fcntl.fcntl(fd, fcntl.F_GETFL)
        if os.isatty(fd):
            with contextlib.suppress(termios.error):
                saved_attrs[fd] = termios.tcgetattr(fd)
    try:
        yield
    finally:
        for fd, attrs in saved_attrs.items():
            with contextlib.suppress(termios.error, OSError):
                termios.tcsetattr(fd, termios.TCSADRAIN, attrs)
        for fd, flags in saved_flags.items():
            with contextlib.suppress(OSError):
                fcntl.fcntl(fd, fcntl.F_SETFL, flags)


def _same_terminal(a: int, b: int) -> bool:
    try:
        return os.isatty(a) and os.isatty(b) and os.fstat(a).st_rdev == os.fstat(b).st_rdev
    except OSError:
        return False


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


class _Guest:
    """One linux.uml process in its own session, waited for without being reaped early.

    The kernel's process group (it forks I/O helpers and one stub process per guest address
    space) is killed while the kernel is still an unreaped zombie, so the group id cannot have
    been reused by then.
    """

    def __init__(
        self,
        cmdline: Sequence[str],
        *,
        env: Mapping[str, str],
        log: Path,
        stdin: int | None,
        pass_fds: Sequence[int],
    ) -> None:
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(
                list(cmdline),
                stdin=stdin,
                stdout=out,
                stderr=subprocess.STDOUT,
                pass_fds=tuple(pass_fds),
                env=dict(env),
                start_new_session=True,
            )
        try:
            self._pidfd: int | None = os.pidfd_open(self.proc.pid)
        except (AttributeError, OSError):
            self._pidfd = None

    def exited(self, wait_s: float) -> bool:
        """Wait up to ``wait_s`` seconds; True once the kernel process has exited (not yet reaped)."""
        if self._pidfd is not None:
            ready, _, _ = select.select([self._pidfd], [], [], max(wait_s, 0.0))
            return bool(ready)
        deadline = time.monotonic() + max(wait_s, 0.0)
        while True:
            info = os.waitid(os.P_PID, self.proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            if info is not None:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def stop(self) -> None:
        """SIGKILL the whole group (a no-op for members already gone), reap the kernel, close up."""
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=10)
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None
        deadline = time.monotonic() + 5
        while _group_alive(self.proc.pid) and time.monotonic() < deadline:
            time.sleep(0.02)


def _group_alive(pgid: int) -> bool:
    """True while a non-zombie process of process group ``pgid`` exists."""
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2 :].split()
        if len(fields) > 2 and fields[0] != "Z" and int(fields[2]) == pgid:
            return True
    return False


def prepare() -> UmlKernel:
    """Everything a guest needs, checked without booting one: kernel, modules, tools, shim.

    Raises :class:`VcanError` saying what to install.
    """
    kernel = find_uml()
    check_guest_tools()
    if xstate_shim() is None and cpu_needs_shim():
        raise VcanError(_shim_missing_message())
    return kernel


def run_in_guest(
    argv: Sequence[str],
    *,
    channel: str,
    cwd: str,
    env: Mapping[str, str],
    timeout: float | None,
    on_timeout: Callable[[float], None] | None = None,
) -> int:
    """Boot a UML guest with ``channel`` up, run ``argv`` in it, return the command's exit status.

    ``timeout`` (seconds) covers the whole guest, boot included; on expiry the guest is killed,
    ``on_timeout(timeout)`` is called and :data:`EXIT_TIMEOUT` returned. Ctrl-C kills the guest
    before ``KeyboardInterrupt`` propagates; SIGTERM/SIGHUP kill it and are then re-delivered.
    Raises :class:`VcanError` when the guest cannot be started or fails before running the command.
    """
    try:
        return _run_in_guest(argv, channel=channel, cwd=cwd, env=env, timeout=timeout, on_timeout=on_timeout)
    except _Signalled as exc:  # the guest is gone by now: die the way the signal meant
        signal.raise_signal(exc.signum)
        raise SystemExit(128 + exc.signum) from None


def _run_in_guest(
    argv: Sequence[str],
    *,
    channel: str,
    cwd: str,
    env: Mapping[str, str],
    timeout: float | None,
    on_timeout: Callable[[float], None] | None,
) -> int:
    kernel = prepare()
    shim = xstate_shim()
    for bad in ("/proc", "/sys", "/dev"):
        if cwd == bad or cwd.startswith(bad + "/"):
            raise VcanError(f"cannot run in {cwd}: inside the guest, {bad} is the guest's own")
    interactive = os.isatty(0) and os.isatty(1)
    guest_env = {k: v for k, v in env.items() if _ENV_NAME_RE.fullmatch(k) and "\0" not in v}
    guest_env[GUEST_ENV_MARKER] = channel
    mem = os.environ.get("BUS_DEFS_UML_MEM", DEFAULT_MEM)
    if not re.fullmatch(r"\d+[KMG]?", mem):
        raise VcanError(f"BUS_DEFS_UML_MEM={mem!r} is not a size such as 1024M")

    folder = Path(tempfile.mkdtemp(prefix="bus_defs-vcan-"))
    child_fds: list[int] = []  # our copies of the fds linux.uml inherits; closed once it started
    pending: list[tuple[int, int]] = []  # (pipe read end, destination fd) to relay
    relays: list[threading.Thread] = []
    guest: _Guest | None = None
    try:
        if re.search(r"\s", str(folder)):
            raise VcanError(f"the temporary folder {folder} contains white space; set TMPDIR to a plain path")

        def pipe_to(dst: int) -> int:
            r, w = os.pipe()
            pending.append((r, dst))
            child_fds.append(w)
            return w

        stderr_line: int | None = 1
        term_size: os.terminal_size | None = None
        if interactive:
            # The terminal itself is the guest's console: line discipline, ^C, job control inside.
            stdin_for_uml: int | None = None  # inherit fd 0
            tty_out = os.dup(1)
            child_fds.append(tty_out)
            consoles = [f"con0=fd:0,fd:{tty_out}"]
            if _same_terminal(1, 2):
                stderr_line = None
            else:
                consoles.append(f"con1=null,fd:{pipe_to(2)}")
            with contextlib.suppress(OSError):
                term_size = os.get_terminal_size(1)
        else:
            stdin_for_uml = subprocess.DEVNULL
            consoles = [f"con0=null,fd:{pipe_to(1)}", f"con1=null,fd:{pipe_to(2)}"]

        modroot = folder / "modroot" / "lib" / "modules"
        modroot.mkdir(parents=True)
        (modroot / kernel.version).symlink_to(kernel.module_dir)
        init = folder / "init.sh"
        init.write_text(
            _init_script(
                kernel=kernel,
                channel=channel,
                argv=argv,
                cwd=cwd,
                env=guest_env,
                folder=folder,
                interactive=interactive,
                stderr_line=stderr_line,
                term_size=term_size,
            )
        )
        init.chmod(0o755)
        cmdline = [
            str(kernel.binary),
            f"umid=bus_defs-{os.getpid()}-{secrets.token_hex(3)}",
            f"uml_dir={folder}",
            f"mem={mem}",
            "rootfstype=hostfs",
            "rootflags=/",
            "rw",
            f"init={init}",
            "con=null",
            *consoles,
            "ssl=null",
            "quiet",
            "loglevel=0",
        ]
        uml_env = dict(os.environ)
        uml_env["TMPDIR"] = _guest_tmpdir_for_uml(folder)
        if shim is not None:
            uml_env["LD_PRELOAD"] = " ".join(filter(None, [str(shim), uml_env.get("LD_PRELOAD", "")]))
        log_path, status_path, failed_path = (
            folder / "linux.uml.log",
            folder / "status",
            folder / "setup-failed",
        )

        with _terminal_restored((0, 1, 2) if interactive else ()), _terminating_signals_raise():
            guest = _Guest(cmdline, env=uml_env, log=log_path, stdin=stdin_for_uml, pass_fds=child_fds)
            while child_fds:
                os.close(child_fds.pop())
            while pending:
                r, dst = pending.pop()
                t = threading.Thread(target=_relay, args=(r, dst), name="bus_defs-uml-relay", daemon=True)
                t.start()
                relays.append(t)
            deadline = None if timeout is None else time.monotonic() + timeout
            reported_at: float | None = None
            while not guest.exited(0.25 if deadline is None else min(0.25, deadline - time.monotonic())):
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    guest.stop()
                    if on_timeout is not None:
                        on_timeout(float(timeout or 0.0))
                    return EXIT_TIMEOUT
                if status_path.exists() or failed_path.exists():
                    reported_at = reported_at or now
                    if now - reported_at > _HALT_GRACE_S:
                        break  # the guest reported but does not halt: stop() below
            guest.stop()
        for t in relays:
            t.join(timeout=10)

        if failed_path.exists():
            step_name = failed_path.read_text(errors="replace").strip()
            details = _tail(folder / "setup.log") or _tail(log_path)
            raise VcanError(
                f"the User-Mode Linux guest could not set up the bus ({step_name})"
                + (f":\n{details}" if details else "")
            )
        try:
            return int(status_path.read_text().strip())
        except (OSError, ValueError):
            details = _tail(log_path)
            hint = ""
            if "ptrace set fp regs failed" in details:
                hint = "\n" + _shim_missing_message()
            raise VcanError(
                "the User-Mode Linux guest stopped without reporting the command's exit status "
                f"(linux.uml exit {guest.proc.returncode})" + (f":\n{details}" if details else "") + hint
            ) from None
    finally:
        if guest is not None:
            guest.stop()
        for fd in child_fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        for r, _dst in pending:  # never handed to a relay thread
            with contextlib.suppress(OSError):
                os.close(r)
        for t in relays:
            t.join(timeout=2)
        shutil.rmtree(folder, ignore_errors=True)
