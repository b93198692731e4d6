#!/usr/bin/env bash
# The main job (set-up included), outputs in ./out; a few lines per step here, each step's whole output
# in out/<step>.log (README: about 5½ minutes from a fresh clone on 2 cores, 3½ once set up):
#   1. set-up (tools/setup.sh: system packages, .venv, the numba cache);
#   2. the ten published design points of the six cases on the calibrated vehicle, margins and Max α
#      beside the published values;
#   3. one transient through the CAN bus (plant and flight-software processes on vcan, natively or in
#      the User-Mode Linux guest), bit-exact against the in-process evaluator, with a candump capture
#      (out/sil_case4_final.log) and a Rerun recording of every frame (`rerun out/sil_case4_final.rrd`);
#   4. one optimisation through the bus (case 1, SQP: every transient on the flight-software and plant
#      processes, benches side by side, journal in out/bus) and the same in process with the bus's wire
#      rounding: out/bus/case1_sqp_bus.json, case1_sqp_wire.json;
#   5. the optimisers on all six cases (the study's ACLDT as the study ran it, one run; the project's
#      every-basis search of it; the modern SQP): out/report/report.md (with the through-the-bus
#      optimisation of 4 beside the in-process one), report.png, caseN.png and results.json;
#   6. the off-nominal tables (spec §7): every case's designs under the four off-nominal conditions,
#      out/robustness/robustness.md and .png.
# Exit status: 0 when every step ran and every final design met its constraints, else the first
# failure's (the steps after a failed one still run where they can).
set -uo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"  # small matrices: one BLAS thread
mkdir -p out out/bus
start=$SECONDS
rc=0

minutes() { local s=$1; if [ "$s" -ge 60 ]; then echo "$((s / 60)) min $((s % 60)) s"; else echo "$s s"; fi; }
# step N TITLE LOG CMD...: run CMD with its output in out/LOG; one line with the time, or the end of the
# log after a failure; the command's status in $step_rc. With soft=K soft_note=TEXT, status K is a
# result (said in one line, kept for the job's status), not a failure.
step() {
  local n=$1 title=$2 log=out/$3 t0=$SECONDS
  shift 3
  "$@" >"$log" 2>&1
  step_rc=$?
  if [ "$step_rc" -eq 0 ]; then
    echo "[$n/6] $title: $(minutes $((SECONDS - t0))) ($log)"
  elif [ "$step_rc" -eq "${soft:--1}" ]; then
    echo "[$n/6] $title: $(minutes $((SECONDS - t0))) ($log); ${soft_note:-}"
    [ "$rc" -ne 0 ] || rc=$step_rc
  else
    echo "[$n/6] $title: FAILED (exit $step_rc) after $(minutes $((SECONDS - t0))); the end of $log:"
    tail -n 12 "$log" | sed 's/^/      | /'
    [ "$rc" -ne 0 ] || rc=$step_rc
  fi
}
summary() { .venv/bin/python tools/main_summary.py "$@" | sed 's/^/      /'; }

echo "acldt-sil main job: outputs in $here/out, each step's output in out/<step>.log"
step 1 "set-up" setup.log bash tools/setup.sh
[ -x .venv/bin/acldt ] || { echo "main: no .venv/bin/acldt after the set-up; see out/setup.log"; exit 1; }

step 2 "the published designs on the calibrated vehicle (computed, published in brackets)" published.log \
  .venv/bin/acldt evaluate-all
summary lines out/published.log '^(vehicle|case|[1-6] )'

step 3 "SIL: case 4 final through the bus (lockstep)" sil.log bash -c \
  '.venv/bin/acldt key init --if-missing &&
   .venv/bin/acldt sil --case 4 --point final --candump out/sil_case4_final.log --rrd out/sil_case4_final.rrd'
summary lines out/sil.log '^(acldt sil: case|Max alpha|in-process|bus:|candump|acldt sil: recorded on the host|new bench key)'

rm -f out/bus/case1_sqp.jsonl out/bus/case1_sqp_bus.failed.json
step 4 "case 1 SQP through the bus (every transient on the flight software) and in process (--wire)" \
  bus_optimize.log bash -c \
  '.venv/bin/acldt optimize --case 1 --method sqp --via-bus --journal out/bus/case1_sqp.jsonl --json \
     > out/bus/case1_sqp_bus.json; bus=$?
   .venv/bin/acldt optimize --case 1 --method sqp --wire --model default --json --quiet > out/bus/case1_sqp_wire.json
   wire=$?; exit $((bus ? bus : wire))'
summary optimize out/bus/case1_sqp_bus.json "through the bus" ||
  { echo "      no bus result: the report has no bus section"
    [ ! -f out/bus/case1_sqp_bus.json ] || mv out/bus/case1_sqp_bus.json out/bus/case1_sqp_bus.failed.json; }
summary optimize out/bus/case1_sqp_wire.json "in process, wire rounding"

soft=1 soft_note="not every final design met its constraints (out/report/report.md)" \
step 5 "the optimisers on the six cases (ACLDT one run, ACLDT every basis, SQP)" report.log \
  .venv/bin/acldt report --cases --out out/report --bus out/bus
summary lines out/report.log '^(case [1-6] [a-z-]+: Max alpha|wrote )'

step 6 "the off-nominal tables of the six cases" robustness.log \
  .venv/bin/acldt report --robustness --out out/robustness
summary lines out/robustness.log '^wrote '

echo "main job: $(minutes $((SECONDS - start))) in all; exit $rc"
exit "$rc"
