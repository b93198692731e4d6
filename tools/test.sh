#!/usr/bin/env bash
# Runs the lint and the whole test suite (set-up included). Extra arguments go to pytest
# (`bash tools/test.sh -m fast`: the inner loop, under 3 minutes; docs/testing.md).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/tools/setup.sh"
cd "$here"
.venv/bin/ruff check --quiet .
# one BLAS thread (the project's matrices are small; see acldt_opt/cli/__init__.py): 3x faster here
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
exec .venv/bin/python -m pytest "$@"
