#!/usr/bin/env bash
# Runs matchpolicy's registration engine and Open3D on the same PLY pairs
# with the same parameters, scores both with registration-bench's
# symmetry-aware scorer (score_pairs.py's definition), and prints success
# at 5°/5 mm and 2°/2 mm, median time per pair and the speed ratio, in one
# run on this machine.
#
# usage: infer/bench/open3d_compare.sh [PAIRS_DIR] [PER_SHAPE]
#   PAIRS_DIR holding a pairs.json is used as it is (e.g. ../shared/pairs-dev);
#   otherwise the project's own pair set is generated there (PER_SHAPE each).
# LAMBDA=x sets Open3D's colored-ICP geometric weight (default 1: geometry
# only, the stronger Open3D variant on clouds whose light changes; 0.968 is
# the paper's). ROUNDS=N (default 3) alternates the two N times and reports
# every round's ratio and the median: on a shared machine the speed of both
# drifts by tens of percent within minutes, the ratio far less.
# Needs: cargo, python3 (a venv with open3d-cpu is created under
# $HOME/.cache/matchpolicy-open3d-venv; Open3D needs libusb-1.0 and libgomp,
# installed with apt-get when missing).
set -euo pipefail
cd "$(dirname "$0")/../.."
pairs="${1:-bench-out/pairs}"
per_shape="${2:-10}"
lambda="${LAMBDA:-1}"
venv="${MP_O3D_VENV:-$HOME/.cache/matchpolicy-open3d-venv}"

if ! ldconfig -p | grep -q libusb-1.0.so.0 || ! ldconfig -p | grep -q libgomp.so.1; then
    apt-get update -qq && apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
fi
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q open3d-cpu numpy
fi

cargo build --release -q -p mp-cli
target_dir="$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')"
if [ ! -f "$pairs/pairs.json" ]; then
    "$target_dir/release/mp-datasets" registration-pairs --out "$pairs" --per-shape "$per_shape"
fi

rounds="${ROUNDS:-3}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
results=()
for k in $(seq "$rounds"); do
    results+=("$("$target_dir/release/registration-bench" "$pairs" --json | tail -n 1)")
    "$venv/bin/python" infer/bench/open3d_registration.py "$pairs" --lambda-geometric "$lambda" \
        --results "$work/open3d-$k.json" > "$work/open3d-$k.out"
    results+=("$("$target_dir/release/registration-bench" "$pairs" --score "$work/open3d-$k.json" --json | tail -n 1)")
done
o3d_version="$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["summary"]["open3d"])' "$work/open3d-1.out")"

python3 - "$o3d_version" "$lambda" "${results[@]}" <<'PY'
import json, statistics, sys
version, lam = sys.argv[1], sys.argv[2]
runs = [json.loads(a)["summary"]["overall"] for a in sys.argv[3:]]
# Both times run from clouds in memory to the final pose (file reading
# excluded on both sides).
print(f"{'round':>5} | {'matchpolicy 5/5 2/2 median ms':>32} | {'Open3D 5/5 2/2 median ms':>32} | {'ratio':>6}")
ratios = []
for k in range(0, len(runs), 2):
    ours, theirs = runs[k], runs[k + 1]
    ratio = theirs["median_ms"] / ours["median_ms"]
    ratios.append(ratio)
    print(f"{k // 2 + 1:>5} | {ours['success_5deg_5mm']:>9.1f}% {ours['success_2deg_2mm']:>6.1f}% {ours['median_ms']:>12.1f} | "
          f"{theirs['success_5deg_5mm']:>9.1f}% {theirs['success_2deg_2mm']:>6.1f}% {theirs['median_ms']:>12.1f} | {ratio:>5.2f}x")
print(f"Open3D {version}, lambda_geometric {lam}; success is per round (Open3D's RANSAC is not seeded, ours is)")
print(f"speed-up (Open3D median / matchpolicy median): {statistics.median(ratios):.2f}x "
      f"(min {min(ratios):.2f}x, max {max(ratios):.2f}x over {len(ratios)} rounds)")
PY
