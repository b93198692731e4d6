#!/usr/bin/env bash
# Idempotent set-up on a fresh Debian/Ubuntu machine: system packages, the virtual environment, the
# project and its Python dependencies. Safe to run again; quiet when everything is already there.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"

apt_pkgs=(user-mode-linux can-utils kmod iproute2 gcc libc6-dev chromium)  # chromium: the Rerun viewer screenshot
missing=()
for p in "${apt_pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup: installing system packages: ${missing[*]}" >&2
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv" >&2
  python3 -m venv .venv
fi
stamp=.venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)
if [ ! -f "$stamp" ]; then
  echo "setup: installing the project and its dependencies into .venv" >&2
  .venv/bin/pip install -q --upgrade pip >/dev/null 2>&1 || true
  .venv/bin/pip install -q -e ".[dev,viz]"
  rm -f .venv/.installed-*
  touch "$stamp"
fi

# numba's on-disk cache for every compiled entry point, filled here on the host: a process that met
# the kernels cold would compile them inside the one-CPU guest (~20 s each; acldt_opt/bench/jit_cache.py)
OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}" .venv/bin/python -m acldt_opt.bench.jit_cache --quiet
