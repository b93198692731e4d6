#!/usr/bin/env bash
# The main job (set-up included): evaluates the ten published design points of the six cases
# on the representative vehicle and prints the table. Extra arguments go to `acldt evaluate-all`.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/tools/setup.sh"
cd "$here"
exec .venv/bin/acldt evaluate-all "$@"
