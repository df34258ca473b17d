#!/bin/sh
# Every black-box example through its Python simulator, each beside the same
# transfer written as expressions: verdict, bound, wall time, simulator calls,
# states simulated and reused, cells decided per simulated state, states per
# refined cell. Run from the repository root after `cargo build --release`;
# `sh benches/blackbox.sh hover thrusters2` runs only those.
set -eu
BIN=target/release/cbc-transfer
PORT=${PORT:-19177}
OUT=$(mktemp -d /tmp/blackbox-bench.XXXXXX)
SIM=
trap 'if [ -n "$SIM" ]; then kill $SIM; fi; rm -rf "$OUT"' EXIT
figures() {
  python3 - "$1" "$2" "$3" <<'PY'
import json, sys
label, seconds, path = sys.argv[1], float(sys.argv[2]), sys.argv[3]
try:
    c = json.load(open(path))
except OSError:
    print(f"{label:<34} {seconds:7.1f} s  no certificate")
    sys.exit()
s = c.get("simulator") or {}
e = c.get("simulation") or {}
print(f"{label:<34} {seconds:7.1f} s  {c['verdict']:<27} bound {c['bound']:.3e}  E {c['E']:.2e}  "
      f"it {c['training'].get('iterations', 0):>5}  calls {s.get('calls', 0):>5}  "
      f"states {s.get('states', 0):>8} (+{s.get('reused', 0)} reused)  "
      f"cells/state {e.get('cells_per_state', 0):.3f}  "
      f"states/refined cell {e.get('states_per_refined_cell', 0):.1f}  "
      f"boxes {c['cells']['boxes_evaluated']:>8}")
PY
}
# example name, simulator script
CASES="pendulum-wrapped:pendulum_wrapped hover:hover thrusters2:thrusters2 thrusters4:thrusters4 pendulum-blackbox:pendulum"
if [ $# -gt 0 ]; then
  CASES=$(for want in "$@"; do for c in $CASES; do if [ "${c%%:*}" = "$want" ]; then echo "$c"; fi; done; done)
fi
for c in $CASES; do
  name=${c%%:*}; script=${c#*:}
  expressions=examples/simulators/$name-expressions.json
  if [ "$name" = pendulum-blackbox ]; then expressions=examples/pendulum.json; fi
  start=$(date +%s.%N)
  "$BIN" run "$expressions" --out "$OUT/$name-expr" --no-figures >/dev/null 2>&1 || true
  end=$(date +%s.%N)
  figures "$name (expressions)" "$(echo "$end - $start" | bc)" "$OUT/$name-expr/certificate.json"
  python3 "examples/simulators/$script.py" --port "$PORT" >/dev/null &
  SIM=$!
  sleep 1
  url=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['target']['dynamics']['simulator']['url'])" "examples/simulators/$name.json")
  sed "s#$url#http://127.0.0.1:$PORT/step#" "examples/simulators/$name.json" >"$OUT/$name.json"
  start=$(date +%s.%N)
  "$BIN" run "$OUT/$name.json" --out "$OUT/$name-sim" --no-figures >/dev/null 2>&1 || true
  end=$(date +%s.%N)
  figures "$name (simulator)" "$(echo "$end - $start" | bc)" "$OUT/$name-sim/certificate.json"
  kill $SIM
  SIM=
done
