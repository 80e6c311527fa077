#!/usr/bin/env bash
# The two regression gates of `make test` (docs/benchmark.md, "Regression gate" and
# "Instruction gate"), side by side where the machine allows it.
#
# Instructions do not depend on the machine's load, time does.  So on a machine with two or more
# CPUs (and taskset), the instruction gate counts on CPU 0 while the time gate times on the
# highest CPU, where it pins itself; when the time gate is done, the counting gets every CPU.
# Measured on the 2-core machine: the time gate's normalised times were the same with and
# without the counting beside it (docs/measurements.md), and both gates take about 60 s
# instead of 48 + 38 s one after the other.  Elsewhere the gates run one after the other.
#
# Usage: tools/gates.sh BIN   (BIN: the folder of the mpc-bench command, e.g. .venv/bin)
# Exit status: the time gate's when it failed, else the instruction gate's.
set -u
bin=${1:?usage: tools/gates.sh BIN}
ncpu=$(nproc 2>/dev/null || echo 1)
if [ "$ncpu" -lt 2 ] || ! command -v taskset >/dev/null 2>&1; then
  "$bin/mpc-bench" regress
  time_status=$?
  "$bin/mpc-bench" regress --counter instructions
  icount_status=$?
  [ "$time_status" -ne 0 ] && exit "$time_status"
  exit "$icount_status"
fi

log=$(mktemp "${TMPDIR:-/tmp}/mpc-bench-icount.XXXXXX")
taskset -c 0 "$bin/mpc-bench" regress --counter instructions >"$log" 2>&1 &
icount=$!
# a background job of a script ignores Ctrl-C: end it (it ends its children) with the script
trap 'kill -TERM "$icount" 2>/dev/null; rm -f "$log"' EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

"$bin/mpc-bench" regress
time_status=$?

# the time gate is done: the running valgrind children and the ones to come may use every CPU
# (-a: every thread of the gate, which starts the children, passes its affinity on to them)
for pid in "$icount" $(pgrep -P "$icount" 2>/dev/null); do
  taskset -a -p -c "0-$((ncpu - 1))" "$pid" >/dev/null 2>&1
done
wait "$icount"
icount_status=$?
trap - EXIT
cat "$log"
rm -f "$log"
if [ "$time_status" -ne 0 ]; then
  exit "$time_status"
fi
exit "$icount_status"
