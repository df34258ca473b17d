#!/bin/sh
# The black-box pendulum through the Python simulator against the same
# transfer with expressions: wall time, simulator calls, states simulated,
# boxes refined. Run from the repository root after `cargo build --release`.
set -eu
BIN=target/release/cbc-transfer
PORT=${PORT:-19177}
OUT=$(mktemp -d /tmp/blackbox-bench.XXXXXX)
python3 examples/simulators/pendulum.py --port "$PORT" >/dev/null &
SIM=$!
trap 'kill $SIM; rm -rf "$OUT"' EXIT
sleep 1
sed "s/127.0.0.1:9100/127.0.0.1:$PORT/" examples/simulators/pendulum-blackbox.json >"$OUT/job.json"
figures() {
  python3 - "$1" "$2" "$3" <<'PY'
import json, sys
label, seconds, path = sys.argv[1], float(sys.argv[2]), sys.argv[3]
c = json.load(open(path))
s = c.get("simulator") or {}
print(f"{label:<12} {seconds:7.1f} s  verdict {c['verdict']:<28} bound {c['bound']:.3e}  "
      f"calls {s.get('calls', 0):>6}  states {s.get('states', 0):>9}  waited {s.get('wait_s', 0):6.1f} s  "
      f"boxes {c['cells']['boxes_evaluated']:>8}  refined {c['cells']['refined']:>6}  "
      f"tightening {c['tightening']['boxes'] if c.get('tightening') else 0}")
PY
}
for case in expressions blackbox; do
  if [ $case = expressions ]; then job=examples/pendulum.json; else job=$OUT/job.json; fi
  start=$(date +%s.%N)
  "$BIN" run "$job" --out "$OUT/$case" >/dev/null 2>&1 || true
  end=$(date +%s.%N)
  figures $case "$(echo "$end - $start" | bc)" "$OUT/$case/certificate.json"
done
