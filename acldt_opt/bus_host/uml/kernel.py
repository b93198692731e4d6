"""Finding the User-Mode Linux kernel, its CAN modules and the host tools its guest's init uses."""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from acldt_opt.errors import VcanError as VcanError  # re-exported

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

#: Exit status when the command did not finish within its timeout (as coreutils ``timeout``).
EXIT_TIMEOUT = 124

_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")
#: PATH of the guest's init (host tools it runs: ip, modprobe, stty, ...).
SETUP_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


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


def find_binary() -> Path | None:
    """The ``linux.uml`` executable on ``PATH`` (or ``/usr/bin``), or ``None``."""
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
    binary = find_binary()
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
        if shutil.which(tool, path=SETUP_PATH) is None:
            raise VcanError(
                f"the User-Mode Linux guest needs '{tool}' from the host: "
                f"install the package {package} (sudo apt-get install {package})"
            )


