#!/usr/bin/env bash
# The whole test suite beside two CPU burners (a busy 2-core machine, load ~4 with the suite's
# own two workers), RUNS times (default 3). Prints each run's last line and load average, and
# exits 0 only if every run was green. The burners are started here and stopped here, by pid.
#   benchmarks/busy_suite.sh [RUNS] [pytest options…]
set -uo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
runs="${1:-3}"; shift || true
burners=()
stop_burners() {
    for pid in "${burners[@]}"; do kill "$pid" 2>/dev/null; done
    for pid in "${burners[@]}"; do wait "$pid" 2>/dev/null; done
}
trap stop_burners EXIT
for _ in 1 2; do
    python3 -c 'while True: pass' &
    burners+=("$!")
done
echo "burners: pids ${burners[*]}" >&2
failed=0
for run in $(seq 1 "$runs"); do
    out="$(mktemp)"
    "$here/dev" test "$@" >"$out" 2>&1
    code=$?
    echo "run $run: exit $code, load $(cut -d' ' -f1-3 /proc/loadavg): $(tail -n 1 "$out")"
    if [ "$code" -ne 0 ]; then
        failed=1
        grep -E "^(FAILED|ERROR)" "$out" | head -20
        echo "run $run: whole output kept in $out"
    else
        rm -f "$out"
    fi
done
exit "$failed"
