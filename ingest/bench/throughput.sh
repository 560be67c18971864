#!/usr/bin/env bash
# Ingest throughput on a long session, side by side with `cat FILE > /dev/null`.
# Writes one phone-on-base episode with 4 cameras at 640x480 and HOLD extra
# seconds at the start (default 60: 4.8 GB uncompressed, as `ros2 bag record`
# writes without a compression preset; ~0.8 GB with --zstd), then times a
# warm `cat` and `mp-ingest --dry-run` (which reads, hashes, finds the
# keyframes and segments the clouds, and writes nothing).
#
# usage: ingest/bench/throughput.sh [OUT_DIR] [--zstd]
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${1:-bench-out/throughput}"
compress="--uncompressed"
[ "${2:-}" = "--zstd" ] && compress=""
hold="${HOLD:-60}"
cargo build --release -q -p mp-cli
bin="$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/release"
file="$out/phone-on-base-0000.mcap"
if [ ! -f "$file" ]; then
    "$bin/mp-datasets" generate --task phone-on-base --cameras 4 --width 640 --height 480 --hold "$hold" $compress --out "$out"
fi
size=$(stat -c %s "$file")
cat "$file" > /dev/null   # warm the page cache for both
t() { local s e; s=$(date +%s.%N); "$@" > /dev/null 2>&1; e=$(date +%s.%N); python3 -c "print($e-$s)"; }
tc=$(t cat "$file")
ti=$(t "$bin/mp-ingest" --dry-run --library "$out/lib" "$file")
python3 - "$size" "$tc" "$ti" <<'PY'
import sys
size, tc, ti = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
mb = size / 1e6
print(f"{mb:.0f} MB: cat {tc:.2f} s ({mb/tc:.0f} MB/s), mp-ingest {ti:.2f} s ({mb/ti:.0f} MB/s), ratio {ti/tc:.2f}x")
PY
