#!/usr/bin/env bash
# Runs matchpolicy's registration engine and Open3D on the same PLY pairs
# with the same parameters, and prints success rates, mean time per pair and
# the speed ratio, in one run on this machine.
#
# usage: infer/bench/open3d_compare.sh [PAIRS_DIR] [PER_SHAPE]
# ROUNDS=N (default 3) alternates the two N times and reports every
# round's ratio and the median: on a shared machine the speed of both
# drifts by tens of percent within minutes, the ratio far less.
# Needs: cargo, python3 (a venv with open3d-cpu is created under
# $HOME/.cache/matchpolicy-open3d-venv; Open3D needs libusb-1.0 and libgomp,
# installed with apt-get when missing).
set -euo pipefail
cd "$(dirname "$0")/../.."
pairs="${1:-bench-out/pairs}"
per_shape="${2:-10}"
venv="${MP_O3D_VENV:-$HOME/.cache/matchpolicy-open3d-venv}"

if ! ldconfig -p | grep -q libusb-1.0.so.0 || ! ldconfig -p | grep -q libgomp.so.1; then
    apt-get update -qq && apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
fi
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q open3d-cpu numpy
fi

cargo build --release -q -p mp-datasets -p mp-infer
target_dir="$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')"
"$target_dir/release/mp-datasets" registration-pairs --out "$pairs" --per-shape "$per_shape"

rounds="${ROUNDS:-3}"
results=()
for _ in $(seq "$rounds"); do
    results+=("$("$target_dir/release/registration-bench" "$pairs" --json | tail -n 1)")
    results+=("$("$venv/bin/python" infer/bench/open3d_registration.py "$pairs" | tail -n 1)")
done

python3 - "${results[@]}" <<'PY'
import json, statistics, sys
runs = [json.loads(a)["summary"] for a in sys.argv[1:]]
# Both times run from clouds in memory to the final pose (file reading
# excluded on both sides).
print(f"{'round':>5} {'matchpolicy':>22} {'Open3D':>22} {'ratio':>7}")
ratios = []
for k in range(0, len(runs), 2):
    ours, theirs = runs[k], runs[k + 1]
    ours_ms = ours["mean_stage_ms"]["total"]
    ratio = theirs["mean_ms"] / ours_ms
    ratios.append(ratio)
    print(f"{k // 2 + 1:>5} {ours['success']:>3}/{ours['pairs']:<3} {ours_ms:>8.1f} ms/pair "
          f"{theirs['success']:>3}/{theirs['pairs']:<3} {theirs['mean_ms']:>8.1f} ms/pair {ratio:>6.2f}x")
o3d = runs[1]["open3d"]
print(f"Open3D {o3d}; success is per round (Open3D's RANSAC is not seeded, ours is)")
print(f"speed-up (Open3D time / matchpolicy time): median {statistics.median(ratios):.2f}x "
      f"(min {min(ratios):.2f}x, max {max(ratios):.2f}x over {len(ratios)} rounds)")
PY
