#!/usr/bin/env bash
# The policy benchmark: success per task with 1 and with 10 demos (scored
# symmetry-aware against the sidecars), the two registration variants, and
# episodes per second with 1 and 10 demos × 5 seeds on 1 and 2 threads.
#
# usage: infer/bench/policy.sh [OUT_DIR] [TEST_EPISODES]   (env TASKS="a b" to choose tasks)
# MP_INFER=/path/to/mp-infer and MP_INGEST=/path/to/mp-ingest run another
# build's (an older commit's, for a before/after) on the same sessions; SPEED=0
# skips the speed table. DEFECTS="--calib-error 2,0.3 --mask-bleed 1.5
# --flying-pixels" records demos and tests alike as a real rig would.
# MASKS=none records demos and tests without instance masks or labels (as a
# robot's own bag), so both are segmented from geometry.
# PER_TASK=1 judges each task at its own tolerance (its clearance) instead
# of 1 cm / 10° for all. The hard benchmark (docs/benchmarks.md) is
#   PER_TASK=1 DEFECTS="--size-jitter 0.15" TASKS="... mug-on-coaster" policy.sh
# BASELINE=/path/to/old/mp-infer adds, per task, the baseline's 10-demo
# success and both builds' seconds per episode at 10 demos × 5 seeds, the
# two run alternately ROUNDS times (default 2; best of each) on the same
# library and logs, with the ratio baseline / new.
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${1:-bench-out/policy}"
tests="${2:-4}"
tasks="${TASKS:-phone-on-base stack-wine plug-charger insert-knife put-plate slide-roll stack-blocks open-door}"
# The whole workspace's binaries, with the workspace's own feature set:
# `-p mp-cli` alone resolves other features and rebuilds most of the graph
# (9-13 min on 2 cores) after any workspace build.
cargo build --release -q --workspace --bins
bin="$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/release"
infer="${MP_INFER:-$bin/mp-infer}"
ingest="${MP_INGEST:-$bin/mp-ingest}"
# REUSE=1 keeps the sessions already generated in OUT_DIR (same tasks,
# same DEFECTS) and redoes only ingest and inference.
nomasks=""
case "${MASKS:-}" in none) nomasks=--no-masks ;; "") ;; *) echo "MASKS must be empty or none"; exit 1 ;; esac
[ "${REUSE:-0}" = 1 ] || rm -rf "$out"
mkdir -p "$out"

rate() {  # per task: successes/keyframes from `mp-datasets score --json`
    "$bin/mp-datasets" score --json ${PER_TASK:+--per-task} "$1" | python3 -c '
import json, sys
rows = [json.loads(l) for l in sys.stdin]
ok = sum(r["success"] for r in rows)
print(f"{ok}/{len(rows)}")'
}

base="${BASELINE:-}"
per_log() { tail -1 "$1" | sed -E 's/.*\(([0-9.]+) s per log\).*/\1/'; }
if [ -n "$base" ]; then
    printf "%-14s %10s %10s %10s %11s %11s %7s\n" task "1 demo" "10 demos" "10 (base)" "s/ep base" "s/ep new" ratio
else
    printf "%-14s %10s %10s %12s %10s\n" task "1 demo" "10 demos" "s/ep (10)" "whole (10)"
fi
for task in $tasks; do
    if [ ! -d "$out/$task/test" ]; then
        "$bin/mp-datasets" generate --task "$task" --episodes 10 --seed 0 ${DEFECTS:-} ${nomasks} --out "$out/$task/demos" 2>/dev/null
        "$bin/mp-datasets" generate --task "$task" --episodes "$tests" --seed 1000 ${DEFECTS:-} ${nomasks} --out "$out/$task/test" 2>/dev/null
    fi
    rm -rf "$out/$task/lib"
    "$ingest" --library "$out/$task/lib" "$out/$task"/demos/*.mcap 2>/dev/null
    "$infer" --library "$out/$task/lib" --demos 1 --out "$out/$task/p1.parquet" "$out/$task"/test/*.mcap > "$out/$task/p1.txt"
    if [ -n "$base" ]; then
        best_base=""; best_new=""
        for _ in $(seq "${ROUNDS:-2}"); do
            "$base" --library "$out/$task/lib" --demos 10 --out "$out/$task/b10.parquet" "$out/$task"/test/*.mcap > "$out/$task/b10.txt"
            "$infer" --library "$out/$task/lib" --demos 10 --out "$out/$task/p10.parquet" "$out/$task"/test/*.mcap > "$out/$task/p10.txt"
            best_base=$(python3 -c "import sys; v=[float(x) for x in sys.argv[1:] if x]; print(min(v))" "$best_base" "$(per_log "$out/$task/b10.txt")")
            best_new=$(python3 -c "import sys; v=[float(x) for x in sys.argv[1:] if x]; print(min(v))" "$best_new" "$(per_log "$out/$task/p10.txt")")
        done
        ratio=$(python3 -c "import sys; print(f'{float(sys.argv[1]) / float(sys.argv[2]):.2f}')" "$best_base" "$best_new")
        printf "%-14s %10s %10s %10s %11s %11s %7s\n" "$task" "$(rate "$out/$task/p1.parquet")" "$(rate "$out/$task/p10.parquet")" "$(rate "$out/$task/b10.parquet")" "$best_base" "$best_new" "$ratio"
        continue
    fi
    "$infer" --library "$out/$task/lib" --demos 10 --out "$out/$task/p10.parquet" "$out/$task"/test/*.mcap > "$out/$task/p10.txt"
    per=$(per_log "$out/$task/p10.txt")
    whole="-"
    if [ -n "${VARIANTS:-}" ]; then
        "$infer" --library "$out/$task/lib" --demos 10 --variant whole --out "$out/$task/pw.parquet" "$out/$task"/test/*.mcap > "$out/$task/pw.txt"
        whole=$(rate "$out/$task/pw.parquet")
    fi
    printf "%-14s %10s %10s %12s %10s\n" "$task" "$(rate "$out/$task/p1.parquet")" "$(rate "$out/$task/p10.parquet")" "$per" "$whole"
done

[ "${SPEED:-1}" = 0 ] && exit 0
echo
echo "speed (phone-on-base, $tests single-step episodes, 5 seeds; wall time per episode):"
task=phone-on-base
[ -d "$out/$task/lib" ] || {
    "$bin/mp-datasets" generate --task "$task" --episodes 10 --seed 0 --out "$out/$task/demos" 2>/dev/null
    "$bin/mp-datasets" generate --task "$task" --episodes "$tests" --seed 1000 --out "$out/$task/test" 2>/dev/null
    "$bin/mp-ingest" --library "$out/$task/lib" "$out/$task"/demos/*.mcap 2>/dev/null
}
printf "%-8s %-8s %10s %10s\n" demos threads "s/episode" "episodes/s"
for demos in 1 10; do
    for jobs in 1 2; do
        start=$(date +%s.%N)
        "$infer" --library "$out/$task/lib" --demos "$demos" --jobs "$jobs" "$out/$task"/test/*.mcap > /dev/null
        end=$(date +%s.%N)
        python3 -c "t=($end-$start)/$tests; print(f'{$demos:<8} {$jobs:<8} {t:10.2f} {1/t:10.2f}')"
    done
done
