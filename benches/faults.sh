#!/usr/bin/env bash
# The fault suite's time: each test of tests/service/faults/ run alone
# (one after another, as on a machine with nothing else to do), its wall
# time printed, then the total against the suite's budget of 5 minutes.
# A figure only, and only meaningful on an idle machine. Postgres tests
# skip without the server binaries unless CBC_TRANSFER_REQUIRE_POSTGRES is
# set (as .ci/run sets it), the disk test without mount rights unless
# CBC_TRANSFER_REQUIRE_MOUNT is set.
#   benches/faults.sh [filter]   (default: every test under faults::)
set -euo pipefail
cd "$(dirname "$0")/.."
filter="${1:-faults::}"
cargo test --release --locked --test service --no-run 2>/dev/null
tests=$(cargo test --release --locked --test service "$filter" -- --list 2>/dev/null |
  sed -n 's/: test$//p')
[ -n "$tests" ] || { echo "no test matches $filter" >&2; exit 1; }
total=0
status=0
for test in $tests; do
  start=$(date +%s.%N)
  if cargo test --release --locked --test service "$test" -- --exact >/dev/null 2>&1; then
    verdict=ok
  else
    verdict=FAILED
    status=1
  fi
  seconds=$(awk -v a="$start" -v b="$(date +%s.%N)" 'BEGIN { print b - a }')
  total=$(awk -v a="$total" -v b="$seconds" 'BEGIN { print a + b }')
  printf '%-90s %-6s %7.1f s\n' "$test" "$verdict" "$seconds"
done
printf '%-90s %-6s %7.1f s (budget 300 s, on an idle machine)\n' total "" "$total"
exit $status
