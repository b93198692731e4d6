#!/usr/bin/env bash
# Runs the lint and the whole test suite (set-up included). Extra arguments go to pytest
# (`bash tools/test.sh -m fast`: the inner loop, on both cores, under 3 minutes; docs/testing.md).
#
# The whole suite (no -m, -k or test path among the arguments) runs in two phases, so that the two
# cores are both used and nothing shares the machine with a real-time run:
#   1. two lanes, one core each: `-m "vcan and not realtime"` (the lockstep bus tests: the one-CPU
#      guest) but for the files of $host_lane_bus, beside `-m "not vcan and not realtime"` (the
#      host's tests) and then the bus tests of $host_lane_bus (so that both lanes end about together);
#   2. `-m realtime` alone (the wall-clock runs, in the guest and over the in-process bus).
# Each lane's part is a pytest session of its own; the suite fails if any session fails.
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
  # the inner loop (`-m fast`) on both cores (pytest-xdist) unless -n is given: 2.4 min here, 6.3 on one
  workers=()
  if [ "${1:-}" = "-m" ] && [ "${2:-}" = "fast" ]; then
    workers=(-n 2)
    for a in "$@"; do case "$a" in -n|-n*|--numprocesses*) workers=() ;; esac; done
  fi
  exec "${pytest[@]}" "$@" "${workers[@]}"
fi

# pytest's exit status 5 is "no test collected": a phase with nothing to run has not failed
ok() { [ "$1" -eq 0 ] || [ "$1" -eq 5 ]; }
logs="$(mktemp -d -t acldt-tests.XXXXXX)"
trap 'rm -rf "$logs"' EXIT
# the bus tests that run on the host's lane after the host's tests (docs/testing.md, "Budgets": the
# host's tests take about half the bus tests' time, so the lanes end together with this file moved)
host_lane_bus=(tests/test_dask_bench.py)
ignore=()
for f in "${host_lane_bus[@]}"; do ignore+=("--ignore=$f"); done
echo "tools/test.sh: phase 1 of 2: the lockstep bus tests (their output follows the host's) beside the host's tests, then ${host_lane_bus[*]}'s bus tests"
"${pytest[@]}" -m "vcan and not realtime" "${ignore[@]}" "$@" > "$logs/bus" 2>&1 &
bus_pid=$!
set +e
"${pytest[@]}" -m "not vcan and not realtime" "$@" 2>&1 | tee "$logs/host"
host_rc=${PIPESTATUS[0]}
echo "tools/test.sh: the bus tests of the host's lane (${host_lane_bus[*]})"
"${pytest[@]}" -m "vcan and not realtime" "$@" "${host_lane_bus[@]}" 2>&1 | tee "$logs/host_bus"
host_bus_rc=${PIPESTATUS[0]}
wait "$bus_pid"
bus_rc=$?
echo "tools/test.sh: the lockstep bus tests:"
cat "$logs/bus"
echo "tools/test.sh: phase 2 of 2: the real-time tests, alone"
"${pytest[@]}" -m realtime "$@" 2>&1 | tee "$logs/realtime"
rt_rc=${PIPESTATUS[0]}
set -e
failed=0
for phase in "host:$host_rc" "host lane's bus:$host_bus_rc" "bus:$bus_rc" "realtime:$rt_rc"; do
  ok "${phase#*:}" || { echo "tools/test.sh: the ${phase%%:*} tests failed (exit status ${phase#*:})" >&2; failed=1; }
done
# one closing line for the three sessions: the sums of their pytest summaries
awk '/ in [0-9.]+s/ && /(passed|failed|error|skipped)/ {
       for (i = 1; i < NF; i++) { n = $i + 0; w = $(i + 1); gsub(/[^a-z]/, "", w)
         if (w == "passed") p += n; else if (w == "failed") f += n; else if (w == "skipped") s += n
         else if (w == "error" || w == "errors") e += n } }
     END { printf "total: %d passed, %d failed, %d skipped\n", p, f + e, s }' \
  "$logs/host" "$logs/host_bus" "$logs/bus" "$logs/realtime"
exit "$failed"
