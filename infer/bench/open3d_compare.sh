#!/usr/bin/env bash
# Runs matchpolicy's registration engine and Open3D on the same PLY pairs
# with the same parameters, and prints success rates, mean time per pair and
# the speed ratio, in one run on this machine.
#
# usage: infer/bench/open3d_compare.sh [PAIRS_DIR] [PER_SHAPE]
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

ours="$("$target_dir/release/registration-bench" "$pairs" --json | tail -n 1)"
theirs="$("$venv/bin/python" infer/bench/open3d_registration.py "$pairs" | tail -n 1)"

python3 - "$ours" "$theirs" <<'PY'
import json, sys
ours = json.loads(sys.argv[1])["summary"]
theirs = json.loads(sys.argv[2])["summary"]
# Both times run from clouds in memory to the final pose (file reading
# excluded on both sides).
ours_ms = ours["mean_stage_ms"]["total"]
print(f"{'':14}{'success':>12}{'mean ms/pair':>15}")
print(f"{'matchpolicy':14}{ours['success']:>5}/{ours['pairs']:<3} ({100*ours['success_rate']:5.1f} %){ours_ms:>9.1f}")
print(f"{'Open3D ' + theirs['open3d']:14}{theirs['success']:>5}/{theirs['pairs']:<3} ({100*theirs['success_rate']:5.1f} %){theirs['mean_ms']:>9.1f}")
print(f"speed-up (Open3D time / matchpolicy time): {theirs['mean_ms'] / ours_ms:.2f}x")
PY
