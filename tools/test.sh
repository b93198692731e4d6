#!/usr/bin/env bash
# Runs the lint and the whole test suite (set-up included). Extra arguments go to pytest
# (`bash tools/test.sh -m fast`: the inner loop, under 3 minutes; docs/testing.md).
#
# The whole suite (no -m, -k or test path among the arguments) runs in three phases, so that the two
# cores are both used and nothing shares the machine with a real-time run:
#   1. `-m "vcan and not realtime"` (the lockstep bus tests: the one-CPU guest) beside
#      `-m "not vcan and not realtime"` (the host's tests): one core each;
#   2. `-m realtime` alone (the wall-clock runs, in the guest and over the in-process bus).
# Each phase is a pytest session of its own; the suite fails if any phase fails.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# ACLDT_TEST_PYTEST: another pytest command (tests/test_structure.py runs the phases on a stand-in)
if [ -z "${ACLDT_TEST_PYTEST:-}" ]; then
  bash "$here/tools/setup.sh"
fi
cd "$here"
.venv/bin/ruff check --quiet .
# one BLAS thread (the project's matrices are small; see acldt_opt/cli/__init__.py): 3x faster here
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
read -r -a pytest <<< "${ACLDT_TEST_PYTEST:-.venv/bin/python -m pytest}"

selects=0
for a in "$@"; do
  case "$a" in
    -m|-k|-m*|-k*|--lf|--last-failed|--sw|--stepwise) selects=1 ;;
    -*) ;;
    *) selects=1 ;;  # a test path
  esac
done
if [ "$selects" -eq 1 ] || [ "${ACLDT_TEST_PHASES:-1}" = "0" ]; then
  exec "${pytest[@]}" "$@"
fi

# pytest's exit status 5 is "no test collected": a phase with nothing to run has not failed
ok() { [ "$1" -eq 0 ] || [ "$1" -eq 5 ]; }
logs="$(mktemp -d -t acldt-tests.XXXXXX)"
trap 'rm -rf "$logs"' EXIT
echo "tools/test.sh: phase 1 of 2: the lockstep bus tests (their output follows the host's) beside the host's tests"
"${pytest[@]}" -m "vcan and not realtime" "$@" > "$logs/bus" 2>&1 &
bus_pid=$!
set +e
"${pytest[@]}" -m "not vcan and not realtime" "$@" 2>&1 | tee "$logs/host"
host_rc=${PIPESTATUS[0]}
wait "$bus_pid"
bus_rc=$?
echo "tools/test.sh: the lockstep bus tests:"
cat "$logs/bus"
echo "tools/test.sh: phase 2 of 2: the real-time tests, alone"
"${pytest[@]}" -m realtime "$@" 2>&1 | tee "$logs/realtime"
rt_rc=${PIPESTATUS[0]}
set -e
failed=0
for phase in "host:$host_rc" "bus:$bus_rc" "realtime:$rt_rc"; do
  ok "${phase#*:}" || { echo "tools/test.sh: the ${phase%%:*} tests failed (exit status ${phase#*:})" >&2; failed=1; }
done
# one closing line for the three sessions: the sums of their pytest summaries
awk '/ in [0-9.]+s/ && /(passed|failed|error|skipped)/ {
       for (i = 1; i < NF; i++) { n = $i + 0; w = $(i + 1); gsub(/[^a-z]/, "", w)
         if (w == "passed") p += n; else if (w == "failed") f += n; else if (w == "skipped") s += n
         else if (w == "error" || w == "errors") e += n } }
     END { printf "total: %d passed, %d failed, %d skipped\n", p, f + e, s }' \
  "$logs/host" "$logs/bus" "$logs/realtime"
exit "$failed"
