#!/usr/bin/env bash
# The README's screenshots: starts the service on a scratch database, runs
# the pendulum and the too-heavy pendulum (a short, not certified run), and
# takes headless-Chromium screenshots of the pages into docs/screenshots/.
# Needs chromium, curl and python3; takes about a minute.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked
bin=target/release/cbc-transfer
scratch=$(mktemp -d)
port=18931
server="http://127.0.0.1:$port"
env -u CBC_TRANSFER_API_TOKEN -u CBC_TRANSFER_CONTROL_TOKEN CBC_TRANSFER_BIND=127.0.0.1:$port \
  CBC_TRANSFER_DB="$scratch/db.sqlite" RUST_LOG=warn "$bin" serve &
pid=$!
trap 'kill $pid; rm -rf "$scratch"' EXIT
until curl -fs "$server/healthz" >/dev/null; do sleep 0.2; done

python3 - "$scratch/heavy.json" <<'PY'
import json, sys
job = json.load(open("examples/pendulum-too-heavy.json"))
job["training"] = {"max_iterations": 1000, "check_every": 500}
json.dump(job, open(sys.argv[1], "w"))
PY
"$bin" submit --server "$server" --wait examples/pendulum.json || true
"$bin" submit --server "$server" --wait "$scratch/heavy.json" || true

jobs=$(curl -fs "$server/v1/jobs")
job_id() { python3 -c 'import json,sys; j=[i for i in json.load(sys.stdin)["items"] if i["name"].startswith(sys.argv[1])][0]; print(j["id"], j.get("controller_id",""))' "$1" <<<"$jobs"; }
read -r pendulum pendulum_controller < <(job_id "pendulum: l=1, m=1 -> l=1.5")
read -r heavy _ < <(job_id "pendulum: l=1, m=1 -> l=3")

shoot() { # name url height
  chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
    --disable-background-networking --disable-component-update --disable-sync \
    --hide-scrollbars --user-data-dir="$scratch/profile-$1" --window-size=1700,"$3" \
    --screenshot="docs/screenshots/$1.png" "$2" 2>/dev/null
}
shoot jobs "$server/" 400
shoot pendulum-job "$server/jobs/$pendulum" 2300
shoot too-heavy-job "$server/jobs/$heavy" 2300
shoot controller "$server/controllers/$pendulum_controller" 500
echo "wrote docs/screenshots/*.png"
