#!/usr/bin/env bash
# Interop: recordings written by mp-datasets, read by the official Python
# readers (mcap + mcap-ros2-support; rosbags for the rosbag2 layout).
# Needs the packages of requirements.txt: when python3 (or $PYTHON) lacks
# them, a venv is made under $HOME/.cache (MP_INTEROP_VENV) and they are
# installed there from PyPI.
set -euo pipefail
cd "$(dirname "$0")/../.."
py="${PYTHON:-python3}"
if ! "$py" -c "import mcap, mcap_ros2, rosbags, numpy, pyarrow, pandas, duckdb, rerun, PIL, mcap_protobuf, foxglove_schemas_protobuf, maturin, pytest, ray, msgpack, websockets" 2>/dev/null; then
    venv="${MP_INTEROP_VENV:-$HOME/.cache/matchpolicy-interop-venv}"
    echo "== the interop packages are missing: installing tests/interop/requirements.txt into $venv"
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check -r tests/interop/requirements.txt
    py="$venv/bin/python"
    export PATH="$venv/bin:$PATH"
fi
target_dir="$(cargo metadata --format-version 1 --no-deps | "$py" -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')"
# The binaries the test build already made (a `cargo build -p ...` here would
# re-resolve features without dev-dependencies and rebuild half the graph).
cargo test --workspace --release --no-run -q 2>/dev/null
gen="$target_dir/release/mp-datasets"
ingest="$target_dir/release/mp-ingest"
infer="$target_dir/release/mp-infer"
viz="$target_dir/release/mp-viz"
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT

echo "== generate (the issue's command, defaults)"
"$gen" generate --task plug-charger --episodes 10 --seed 0 --out "$out/default"
echo "== generate (contract options)"
"$gen" generate --task stack-blocks --out "$out/opts" --color bgr8 --depth 32FC1 --mask16 --keyframes --profile --width 160 --height 128
"$gen" generate --task open-door --out "$out/bag" --rosbag2 --width 160 --height 128
"$gen" generate --task phone-on-base --out "$out/clean" --no-noise --depth 32FC1 --width 320 --height 240

echo "== decode every message"
"$py" tests/interop/decode_mcap.py "$out"/default/*.mcap "$out"/opts/*.mcap "$out/bag/open-door-0000"
echo "== geometry from the recorded messages"
"$py" tests/interop/check_geometry.py "$out/clean/phone-on-base-0000.mcap"
echo "== ingest the foreign samples, read the library with pyarrow and DuckDB"
samples=../shared/samples
passed=5
if [ -d "$samples" ]; then
    "$ingest" --library "$out/lib" "$samples/mug-on-plate.mcap" "$samples/stack-two-rosbag2"
    "$ingest" --library "$out/lib" --profile "$samples/duck-in-tray-profile.profile.toml" "$samples/duck-in-tray-profile.mcap"
    "$ingest" --library "$out/lib" "$samples/mug-on-plate.mcap"   # again: adds nothing
    "$py" tests/interop/read_library.py "$out/lib" 12
else
    echo "skipped: $samples is absent (the other simulator's recordings sit beside the clone in CI)"
    passed=$((passed - 1))
fi
echo "== LeRobot v3.0 export (mp-export lerobot), read back with pyarrow and pandas as LeRobot reads it"
# A damaged input among them: named, exit status 2, the rest exported.
# MP_LEROBOT_PYTHON=/path/to/python with lerobot installed (it pulls in
# torch, too heavy for CI) also opens it with LeRobotDataset.
lr_sessions=("$out"/default/plug-charger-000[0-2].mcap)
[ -d "$samples" ] && lr_sessions+=("$samples/mug-on-plate.mcap" "$samples/stack-two-rosbag2")
printf 'not a recording' > "$out/notes.mcap"
rc=0
"$target_dir/release/mp-export" lerobot --out "$out/lerobot" "${lr_sessions[@]}" "$out/notes.mcap" || rc=$?
[ "$rc" = 2 ] || { echo "mp-export with a damaged input exited $rc, not 2"; exit 1; }
"$py" tests/interop/check_lerobot.py "$out/lerobot" "$ingest" "${lr_sessions[@]}"
if [ -n "${MP_LEROBOT_PYTHON:-}" ]; then
    HF_HOME="$out/hf" "$MP_LEROBOT_PYTHON" tests/interop/check_lerobot.py "$out/lerobot" "$ingest" "${lr_sessions[@]}" --lerobot
else
    echo "LeRobotDataset check skipped: set MP_LEROBOT_PYTHON to a Python with lerobot installed"
fi
echo "== a session written by the official Python writer ingests like ours"
"$py" tests/interop/rewrite_with_python.py "$out/default/plug-charger-0000.mcap" "$out/python-writer.mcap"
"$ingest" --library "$out/lib-ours" "$out/default/plug-charger-0000.mcap"
"$ingest" --library "$out/lib-python" "$out/python-writer.mcap"
"$py" tests/interop/compare_libraries.py "$out/lib-ours" "$out/lib-python"
"$py" tests/interop/read_library.py "$out/lib-python" 3
echo "== the same session as a rosbag2 sqlite3 bag written by rosbags (plain, file- and message-compressed) ingests to the same samples"
for mode in "" file message; do
    "$py" tests/interop/to_sqlite_with_rosbags.py "$out/default/plug-charger-0000.mcap" "$out/sqlite-bag$mode" $mode
    "$ingest" --library "$out/lib-sqlite$mode" "$out/sqlite-bag$mode"
    "$py" tests/interop/compare_libraries.py "$out/lib-ours" "$out/lib-sqlite$mode"
done
echo "== compressed and Foxglove sessions re-encoded by the official Python packages ingest to the same samples"
"$py" tests/interop/reencode_with_python.py ros2-compressed "$out/default/plug-charger-0000.mcap" "$out/ros2-compressed.mcap"
"$py" tests/interop/reencode_with_python.py foxglove "$out/default/plug-charger-0000.mcap" "$out/foxglove.mcap"
"$ingest" --library "$out/lib-ros2-compressed" "$out/ros2-compressed.mcap"
"$ingest" --library "$out/lib-foxglove" --profile "$out/foxglove.profile.toml" "$out/foxglove.mcap"
"$py" tests/interop/compare_libraries.py "$out/lib-ours" "$out/lib-ros2-compressed" --colour-tolerance 6
"$py" tests/interop/compare_libraries.py "$out/lib-ours" "$out/lib-foxglove"
echo "== the same compressed and Foxglove sessions exported to LeRobot"
"$target_dir/release/mp-export" lerobot --out "$out/lerobot-compressed" "$out/ros2-compressed.mcap"
"$py" tests/interop/check_lerobot.py "$out/lerobot-compressed" "$ingest" "$out/ros2-compressed.mcap"
"$target_dir/release/mp-export" lerobot --out "$out/lerobot-foxglove" --profile "$out/foxglove.profile.toml" "$out/foxglove.mcap"
"$py" tests/interop/check_lerobot.py "$out/lerobot-foxglove" "$ingest" "$out/foxglove.mcap" --profile "$out/foxglove.profile.toml"
echo "== the damaged-input corpus (tests/fuzz/make_corpus.py) through mp-ingest and mp-infer"
tests/fuzz/replay.sh "$target_dir/release" "$py"
echo "== kill -9 during ingest, 50 times: the library stays readable and complete"
tests/fuzz/kill_ingest.sh "$target_dir/release" "$py"
echo "== Rerun recordings, checked with the Rerun SDK (rerun-sdk, RrdReader)"
rerun analytics disable >/dev/null 2>&1 || true
"$gen" generate --task phone-on-base --episodes 2 --seed 0 --out "$out/viz/demos"
"$gen" generate --task phone-on-base --episodes 1 --seed 50 --out "$out/viz/test"
"$ingest" --library "$out/viz/lib" "$out"/viz/demos/*.mcap
"$infer" --library "$out/viz/lib" --seeds 1 --rerun "$out/viz/run.rrd" "$out"/viz/test/*.mcap
# The predictions file, as a user reads it: every demo's candidacy per row.
"$infer" --library "$out/viz/lib" --seeds 1 --all-demos --out "$out/viz/pred.parquet" "$out"/viz/test/*.mcap > /dev/null
"$py" tests/interop/read_predictions.py "$out/viz/pred.parquet" 3
"$viz" library "$out/viz/lib" --out "$out/viz/lib.rrd"
# A two-step episode, whose recording (three 320x240 cameras at each
# step) must stay under 3 MB so that a batch of a hundred stays practical.
"$gen" generate --task stack-blocks --episodes 2 --seed 0 --out "$out/viz/two-demos"
"$gen" generate --task stack-blocks --episodes 1 --seed 50 --out "$out/viz/two-test"
"$ingest" --library "$out/viz/two-lib" "$out"/viz/two-demos/*.mcap
"$infer" --library "$out/viz/two-lib" --seeds 1 --rerun "$out/viz/two.rrd" "$out"/viz/two-test/*.mcap
# With the demos' recordings gone, the library view says so.
mv "$out/viz/demos" "$out/viz/demos-gone"
"$viz" library "$out/viz/lib" --out "$out/viz/lib-gone.rrd"
mv "$out/viz/demos-gone" "$out/viz/demos"
# Without masks: the instances, the plane's and gripper's points, the choice.
"$gen" generate --task phone-on-base --episodes 1 --seed 0 --no-masks --out "$out/viz/nm-demos"
"$gen" generate --task phone-on-base --episodes 1 --seed 50 --no-masks --out "$out/viz/nm-test"
"$ingest" --library "$out/viz/nm-lib" "$out"/viz/nm-demos/*.mcap
"$infer" --library "$out/viz/nm-lib" --seeds 1 --rerun "$out/viz/nm.rrd" "$out"/viz/nm-test/*.mcap
"$ingest" --inspect --segment geometric --rerun "$out/viz/inspect.rrd" "$out"/viz/nm-test/*.mcap > /dev/null
"$ingest" --inspect --rerun "$out/viz/inspect-masked.rrd" "$out"/viz/two-test/*.mcap > /dev/null
"$py" tests/interop/check_rrd.py "$out/viz/lib" "$out/viz/run.rrd" "$out/viz/lib.rrd" \
    "$out/viz/two-lib" "$out/viz/two.rrd" 3 "$out/viz/lib-gone.rrd" "$out/viz/nm.rrd" "$out/viz/inspect.rrd" \
    "$out/viz/inspect-masked.rrd"
echo "== the Python package: its wheel built with maturin (the same target directory), then pytest"
# One build: maturin reuses what the workspace build compiled.
"$py" -m maturin build --release --quiet -m python/Cargo.toml --out "$out/wheel"
"$py" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps "$out"/wheel/matchpolicy-*.whl
(cd "$out" && MP_BIN_DIR="$target_dir/release" "$py" -m pytest -q -p no:cacheprovider "$OLDPWD/python/tests")
echo "interop: $((passed + 6)) passed, 0 failed"
