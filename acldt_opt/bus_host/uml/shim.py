"""The XSTATE shim: an ``LD_PRELOAD`` library for ``linux.uml`` on hosts whose CPUs have AMX.

Every guest process dies at its first context switch there ("userspace - ptrace set fp regs
failed, errno = 14"): UML 6.1 restores a task's FPU state with a 2696-byte XSTATE buffer, and the
host kernel rejects anything shorter than its own XSAVE size (11008 bytes with AMX tile data).
``shim.c`` (package data next to this module) pads those calls; it is compiled once with the
system C compiler and cached per source version.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

from acldt_opt.bus_host.uml.kernel import VcanError
from bus_defs.atomic import write_atomic

#: The shim's C source file (package data).
SHIM_SOURCE_NAME = "shim.c"


def shim_source() -> str:
    """The C source of the shim, as shipped in the package."""
    return resources.files("acldt_opt.bus_host.uml").joinpath(SHIM_SOURCE_NAME).read_text(encoding="utf-8")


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
        src.write_text(shim_source())
        proc = subprocess.run(
            [compiler, "-O2", "-shared", "-fPIC", "-o", str(out), str(src), "-ldl"],
            check=False,
            capture_output=True,
            text=True,
            timeout=120,
        )
        if proc.returncode != 0:
            raise VcanError(f"compiling it failed:\n{proc.stderr.strip()}")
        write_atomic(target, out.read_bytes(), mode=0o755)  # atomic: concurrent builders race harmlessly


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
    then dies of the XSTATE problem is reported with that reason by :func:`acldt_opt.bus_host.uml.run_in_guest`.
    """
    global _shim_problem
    name = f"uml-xstate-shim-{hashlib.sha256(shim_source().encode()).hexdigest()[:16]}.so"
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


def shim_missing_message() -> str:
    return (
        "this CPU has AMX, whose register state is too large for the User-Mode Linux 6.1 kernel; "
        f"bus_defs pads it with a small shim for linux.uml, but could not build it "
        f"({_shim_problem or 'unknown reason'}). Install a C compiler: sudo apt-get install gcc libc6-dev"
    )
