"""Where the bench keeps what persists between runs: the bench key, the freshness counters of both
nodes, the shared guests' folders and the optimisation journals (README, "State").

Per checkout by default, so that two checkouts (two engineers' worktrees, a fresh clone beside a
working one) never share a key, a counter or a guest: ``<checkout>/.acldt/`` (git-ignored) when the
code runs from a git checkout. One folder for all of it when ``$ACLDT_STATE_DIR`` is set. Per user
(``$XDG_STATE_HOME/acldt``, the key under ``$XDG_CONFIG_HOME/acldt``) for an installed package that
is no checkout. Each file's own variable (``$ACLDT_BENCH_KEY``, ``$ACLDT_FSW_STATE``,
``$ACLDT_PLANT_STATE``, ``$BUS_DEFS_BENCH_DIR``) and each command's option win over all of these.

Standard library only: the bus host (:mod:`acldt_opt.bus_host`) uses it too.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Final

__all__ = ["ENV_STATE_DIR", "STATE_FOLDER", "STATE_HELP", "checkout_root", "state_dir", "state_file"]

#: Environment variable naming the one folder of every persisted file.
ENV_STATE_DIR: Final = "ACLDT_STATE_DIR"
#: The folder of a checkout's state, at the checkout's root (in .gitignore).
STATE_FOLDER: Final = ".acldt"
#: What the bench commands' ``--help`` says about it (``acldt sil``, ``acldt key``).
STATE_HELP: Final = (
    "state between runs, per checkout by default (README, 'State'): the bench key, the flight software's "
    "counters, the plant's counter, the shared guests' folders and the journals live in the checkout's .acldt/ "
    "(git-ignored), or all in $ACLDT_STATE_DIR; each has its own variable too: $ACLDT_BENCH_KEY (the key file), "
    "$ACLDT_FSW_STATE (the flight software's freshness and table version), $ACLDT_PLANT_STATE (the plant's last "
    "accepted freshness value), $BUS_DEFS_BENCH_DIR (the shared guests of `acldt vcan up`)")


def checkout_root() -> Path | None:
    """The git checkout this code runs from (the folder holding ``bus_defs/``, ``.git`` and
    ``pyproject.toml``), or None for an installed package."""
    root = Path(__file__).resolve().parent.parent
    return root if (root / ".git").exists() and (root / "pyproject.toml").is_file() else None


def state_dir(environ: Mapping[str, str] | None = None) -> Path | None:
    """``$ACLDT_STATE_DIR``, else ``<checkout>/.acldt``, else None (an installed package: per user)."""
    env = os.environ if environ is None else environ
    if env.get(ENV_STATE_DIR):
        return Path(env[ENV_STATE_DIR]).expanduser().absolute()
    root = checkout_root()
    return None if root is None else root / STATE_FOLDER


def state_file(name: str, env_var: str | None = None, *, kind: str = "state",
               environ: Mapping[str, str] | None = None) -> Path:
    """Where the persisted file (or folder) ``name`` lives: ``$<env_var>`` if set, else
    ``state_dir()/name``, else per user ``$XDG_STATE_HOME/acldt/name`` (``kind="config"``:
    ``$XDG_CONFIG_HOME``; ``~/.local/state`` and ``~/.config`` without them)."""
    env = os.environ if environ is None else environ
    if env_var and env.get(env_var):
        return Path(env[env_var]).expanduser()
    folder = state_dir(env)
    if folder is not None:
        return folder / name
    xdg, fallback = ("XDG_CONFIG_HOME", (".config",)) if kind == "config" else ("XDG_STATE_HOME", (".local", "state"))
    base = Path(env[xdg]) if env.get(xdg) else Path.home().joinpath(*fallback)
    return base / "acldt" / name
