#!/usr/bin/env bash
# The engine benchmark against an earlier commit, in one run on the same
# machine state: per case, old and current alternate, and the table puts
# their figures side by side (medians over the runs).
#
#   benches/baseline.sh                       # builds both, then runs them
#   BASE_REV=64157e7^ CASES="dc-motor pendulum drone" RUNS=5 benches/baseline.sh
#
# BASE_REV (default 454a157, the commit before the affine warm start and the
# one-coordinate block split) is checked out as a detached worktree in
# BASE_DIR (default target/baseline-worktree-REV) with its own target
# directory and built with its own Cargo.lock (--locked). CASES (default the
# paper's three and the two generated examples) are bench labels; each runs
# RUNS times (default 3), except chain6 and cartpole, LONG_RUNS times
# (default 1: before the warm start each spent its 300 s training budget and
# a final pass of minutes). Wall time is the whole transfer (source check,
# training with its checks, final certificate with tightening); bisections
# are the final pass's refined boxes; peak RSS is the process's, reset
# before each case.
set -euo pipefail

root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
base_rev=${BASE_REV:-454a157}
base_dir=${BASE_DIR:-$root/target/baseline-worktree-${base_rev//[^A-Za-z0-9]/_}}
cases=${CASES:-dc-motor pendulum drone chain6 cartpole}
runs=${RUNS:-3}
long_runs=${LONG_RUNS:-1}
out=$(mktemp -d "${TMPDIR:-/tmp}/baseline-bench.XXXXXX")
trap 'rm -rf "$out"' EXIT

if [ ! -e "$base_dir/Cargo.toml" ]; then
    git -C "$root" worktree add --detach "$base_dir" "$base_rev"
fi

# The engine benchmark's executable, built in $1 with its own target dir.
bench_binary() {
    (cd "$1" && CARGO_TARGET_DIR="$1/target" cargo bench --locked --bench engine \
        --no-run --message-format=json) |
        python3 -c '
import json, sys
# The bench target alone: the build also lists the cbc-transfer binary
# (the service tests need it), which must not be mistaken for it.
for line in sys.stdin:
    msg = json.loads(line)
    if msg.get("reason") == "compiler-artifact" and "bench" in msg["target"]["kind"]:
        print(msg["executable"])'
}

# Runs benchmark binary $3 in directory $2 on case $4 until that case's row
# is out (the binary goes on to the rows its filter also matches, which are
# not compared), into file $1.
run_case() {
    local file=$1 dir=$2 bin=$3 case=$4
    : >"$file"
    (cd "$dir" && exec "$bin" --bench "$case") >"$file" 2>/dev/null &
    local pid=$!
    while kill -0 "$pid" 2>/dev/null && ! grep -q "^| $case[ |]" "$file"; do
        sleep 0.2
    done
    kill "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
}

# BASE_BIN / CURRENT_BIN name already built executables (no build then).
base_bin=${BASE_BIN:-$(bench_binary "$base_dir")}
current_bin=${CURRENT_BIN:-$(bench_binary "$root")}
echo "baseline $base_rev: $base_bin"
echo "current $(git -C "$root" rev-parse --short HEAD): $current_bin"
echo "load before: $(uptime)"
for case in $cases; do
    n=$runs
    case $case in chain6 | cartpole) n=$long_runs ;; esac
    for run in $(seq "$n"); do
        run_case "$out/base.$case.$run" "$base_dir" "$base_bin" "$case"
        run_case "$out/current.$case.$run" "$root" "$current_bin" "$case"
    done
done
echo "load after: $(uptime)"

python3 - "$out" $cases <<'PY'
import glob, statistics, sys

out, cases = sys.argv[1], sys.argv[2:]

def row(path, case):
    for line in open(path):
        cells = [c.strip() for c in line.split("|")[1:-1]]
        if cells and cells[0].split()[0] == case:
            return cells
    raise SystemExit(f"{path}: no row for {case}")

def figures(cells):
    # "before -> after, N boxes, S s, Stop"
    tightening = [p.strip() for p in cells[13].split(",")]
    return {"verdict": cells[1], "iterations": cells[3], "wall": float(cells[2]),
            "tight_s": float(tightening[2].split()[0]),
            "bisections": int(cells[10].split("/")[2].replace(" ", "")),
            "bound": cells[8].split("/")[2].strip(), "rss": float(cells[-1])}

med = statistics.median
print("\nmedians over the runs; seconds, MiB\n")
print("| case | runs | verdict old / new | iterations old / new | local bound old / new "
      "| wall old | wall new (tightening) | wall new ÷ old | bisections old / new "
      "| peak RSS old / new |")
print("|---|---|---|---|---|---|---|---|---|---|")
for case in cases:
    old = [figures(row(p, case)) for p in sorted(glob.glob(f"{out}/base.{case}.*"))]
    new = [figures(row(p, case)) for p in sorted(glob.glob(f"{out}/current.{case}.*"))]
    m = lambda fs, k: med([f[k] for f in fs])
    print(f"| {case} | {len(new)} | {old[0]['verdict']} / {new[0]['verdict']} "
          f"| {old[0]['iterations']} / {new[0]['iterations']} "
          f"| {old[0]['bound']} / {new[0]['bound']} "
          f"| {m(old, 'wall'):.1f} | {m(new, 'wall'):.1f} ({m(new, 'tight_s'):.1f}) "
          f"| {m(new, 'wall') / m(old, 'wall'):.2f} "
          f"| {m(old, 'bisections'):.0f} / {m(new, 'bisections'):.0f} "
          f"| {m(old, 'rss'):.0f} / {m(new, 'rss'):.0f} |")
PY
