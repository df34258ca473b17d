#!/usr/bin/env bash
# Load that does not stop, for ten minutes (CI runs the same test for one):
# 1 000 submissions at once, 200 event streams, /control on four connections
# and a burst of submissions every two seconds, against the release binary.
# Prints the /control latencies per 10 s, the server's memory and open files
# after the warm-up, and what was accepted and refused. Figures only: the
# test asserts no leak, no hang and that every accepted job ends.
#   benches/soak.sh [seconds]   (default 600)
set -euo pipefail
cd "$(dirname "$0")/.."
CBC_TRANSFER_SOAK_S="${1:-600}" cargo test --release --test service \
  faults::load -- --nocapture
