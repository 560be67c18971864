#!/usr/bin/env bash
# The whole job on built-in synthetic sessions: generate demonstrations and
# test episodes for two tasks, ingest the demos into a Parquet library, run
# the Match Policy on the test episodes, print the per-task table, write the
# predictions (Parquet and CSV) and a Rerun recording, and score the
# predictions against the ground truth, symmetry-aware. No downloads; a few
# minutes on 2 cores once built (the first build of the workspace, on a
# fresh clone: about 15 minutes; 17.8 in all, measured on 2026-12-24).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-quickstart-out}"
# The whole workspace's binaries, with the workspace's own feature set:
# `-p mp-cli` alone resolves other features and rebuilds most of the graph
# (9-13 min on 2 cores) after any workspace build.
cargo build --release -q --workspace --bins
bin="$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/release"
rm -rf "$out"
for task in phone-on-base slide-roll; do
    "$bin/mp-datasets" generate --task "$task" --episodes 3 --seed 0 --out "$out/demos"
    "$bin/mp-datasets" generate --task "$task" --episodes 2 --seed 100 --out "$out/test"
done
"$bin/mp-ingest" --library "$out/library" "$out"/demos/*.mcap
"$bin/mp-infer" --library "$out/library" --seeds 2 --out "$out/predictions.parquet" \
    --csv "$out/predictions.csv" --rerun "$out/quickstart.rrd" "$out"/test/*.mcap
"$bin/mp-datasets" score "$out/predictions.parquet"
echo "predictions: $out/predictions.parquet (and .csv); library: $out/library; recording: rerun $out/quickstart.rrd"
