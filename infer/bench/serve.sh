#!/usr/bin/env bash
# mp-serve under load, on loopback: libraries of 1 and 10 demos per key
# (phone-on-base, three 320x240 cameras), 8 test sessions' step requests
# sent by 1, 4 and 16 clients (`mp-serve load`) as segmented clouds and as
# the three cameras' images (the camera form), then a soak with every
# third request a fault. Prints the tables docs/benchmarks.md records.
#   infer/bench/serve.sh [OUT_DIR] [REQUESTS]
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${1:-bench-out/serve}"
requests="${2:-48}"
cargo build --release -q --workspace --bins
bin="$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/release"
rm -rf "$out"
"$bin/mp-datasets" generate --task phone-on-base --episodes 10 --seed 0 --out "$out/demos" >/dev/null
"$bin/mp-datasets" generate --task phone-on-base --episodes 8 --seed 100 --out "$out/test" >/dev/null
"$bin/mp-ingest" --library "$out/lib10" "$out"/demos/*.mcap >/dev/null
"$bin/mp-ingest" --library "$out/lib1" "$out/demos/phone-on-base-0000.mcap" >/dev/null
port=$((20000 + RANDOM % 20000))
for run in lib1 lib10 lib1-cameras lib10-cameras soak; do
    lib="${run%-cameras}"
    form=()
    [ "$run" != "$lib" ] && form=(--cameras)
    dir="$out/${lib/soak/lib1}"
    "$bin/mp-serve" --library "$dir" --bind "127.0.0.1:$port" 2>"$out/$run.log" &
    pid=$!
    for _ in $(seq 100); do curl -sf "http://127.0.0.1:$port/healthz" >/dev/null 2>&1 && break; sleep 0.2; done
    echo "== $run"
    if [ "$lib" = soak ]; then
        "$bin/mp-serve" load "$out"/test/*.mcap --url "ws://127.0.0.1:$port" --clients 1,4,16 \
            --requests "$((requests * 3 / 2))" --fault-every 3 --server-pid "$pid"
    else
        "$bin/mp-serve" load "$out"/test/*.mcap --url "ws://127.0.0.1:$port" --clients 1,4,16 \
            --requests "$requests" --server-pid "$pid" "${form[@]}"
    fi
    kill -TERM "$pid"
    wait "$pid"
done
