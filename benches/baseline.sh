#!/usr/bin/env bash
# The engine benchmark against the one of the commit before soundness II
# (64157e7^, before rigorous point values and tightening), in one run on the
# same machine state: dc-motor, pendulum and drone, old and current
# alternating, RUNS times (default 3), medians printed.
#
#   benches/baseline.sh                 # builds both, then runs them
#   BASE_DIR=/path RUNS=5 benches/baseline.sh
#
# The old commit is checked out as a detached worktree in BASE_DIR (default
# target/baseline-worktree) with its own target directory, and built with its
# own Cargo.lock (--locked). The verdict time is the current wall time less
# tightening (new work that only sharpens the reported bound, reported
# apart); the old commit has no tightening. Wall time is the whole transfer
# (source check, training with its checks, final certificate); the local
# pass column is one more full local pass on the final network, timed alone.
set -euo pipefail

root=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
base_rev=${BASE_REV:-64157e7^}
base_dir=${BASE_DIR:-$root/target/baseline-worktree}
runs=${RUNS:-3}
out=$(mktemp -d "${TMPDIR:-/tmp}/baseline-bench.XXXXXX")
trap 'rm -rf "$out"' EXIT

if [ ! -e "$base_dir/Cargo.toml" ]; then
    git -C "$root" worktree add --detach "$base_dir" "$base_rev"
fi

# The engine benchmark's executable, built in $1 with its own target dir.
bench_binary() {
    (cd "$1" && CARGO_TARGET_DIR="$1/target" cargo bench --locked --bench engine \
        --no-run --message-format=json) |
        grep -o '"executable":"[^"]*"' | tail -1 | cut -d'"' -f4
}

# Runs a benchmark binary until its drone row is out (both print dc-motor,
# pendulum, drone first; what follows is not compared), into file $1.
run_three_cases() {
    local file=$1
    shift
    : >"$file"
    "$@" >"$file" 2>/dev/null &
    local pid=$!
    while kill -0 "$pid" 2>/dev/null && ! grep -q '^| drone |' "$file"; do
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
for run in $(seq "$runs"); do
    (cd "$base_dir" && run_three_cases "$out/base.$run" "$base_bin" --bench)
    (cd "$root" && run_three_cases "$out/current.$run" "$current_bin" --bench dc-motor pendulum drone)
done
echo "load after: $(uptime)"

python3 - "$out" "$runs" <<'EOF'
import statistics, sys

out, runs = sys.argv[1], int(sys.argv[2])

def rows(path):
    """label -> cells of its table row."""
    table = {}
    for line in open(path):
        cells = [c.strip() for c in line.split("|")[1:-1]]
        if cells and cells[0] in ("dc-motor", "pendulum", "drone"):
            table[cells[0]] = cells
    return table

def figures(cells, current):
    wall = float(cells[2])
    local = float(cells[6].split()[0])
    tight_s, tight_boxes = 0.0, 0
    if current:
        # "before -> after, N boxes, S s, Stop"
        parts = [p.strip() for p in cells[13].split(",")]
        tight_boxes = int(parts[1].split()[0])
        tight_s = float(parts[2].split()[0])
    return {"wall": wall, "verdict": wall - tight_s, "local": local,
            "tight_s": tight_s, "tight_boxes": tight_boxes, "iterations": cells[3],
            "verdict_name": cells[1]}

med = statistics.median
print(f"\n{runs} runs each, medians (seconds)\n")
print("| case | verdict old / new | iterations old / new | wall old | wall new | "
      "tightening new (boxes) | verdict time new (wall − tightening) | verdict new ÷ old | "
      "local pass old / new | local new ÷ old |")
print("|---|---|---|---|---|---|---|---|---|---|")
for case in ("dc-motor", "pendulum", "drone"):
    old = [figures(rows(f"{out}/base.{r}")[case], False) for r in range(1, runs + 1)]
    new = [figures(rows(f"{out}/current.{r}")[case], True) for r in range(1, runs + 1)]
    o = {k: med([f[k] for f in old]) for k in ("wall", "local")}
    n = {k: med([f[k] for f in new]) for k in ("wall", "verdict", "local", "tight_s", "tight_boxes")}
    print(f"| {case} | {old[0]['verdict_name']} / {new[0]['verdict_name']} "
          f"| {old[0]['iterations']} / {new[0]['iterations']} "
          f"| {o['wall']:.2f} | {n['wall']:.2f} | {n['tight_s']:.2f} ({n['tight_boxes']:.0f}) "
          f"| {n['verdict']:.2f} | {n['verdict'] / o['wall']:.2f} "
          f"| {o['local']:.3f} / {n['local']:.3f} | {n['local'] / o['local']:.2f} |")
EOF
