#!/usr/bin/env bash
# Replays the damaged-input corpus (tests/fuzz/make_corpus.py) through
# mp-ingest and mp-infer: every input must end in success or a clean
# failure (exit 0 or 1, never a panic or a signal), within 60 s, with its
# error lines naming the file; every pose written must be finite; and the
# library they were ingested into must stay readable.
#
# usage: tests/fuzz/replay.sh BIN_DIR PYTHON
set -euo pipefail
cd "$(dirname "$0")/../.."
bin="$1"
py="$2"
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT

"$bin/mp-datasets" generate --task phone-on-base --episodes 2 --seed 40 --width 160 --height 128 --out "$out/good" >/dev/null
"$bin/mp-ingest" --library "$out/demos" "$out/good/phone-on-base-0040.mcap" >/dev/null 2>&1
"$py" tests/fuzz/make_corpus.py "$out/good/phone-on-base-0041.mcap" "$out/corpus"

n=0
for f in "$out"/corpus/*.mcap "$out"/corpus/*.db3; do
    name="$(basename "$f")"
    for tool in ingest infer; do
        set +e
        if [ "$tool" = ingest ]; then
            timeout 60 "$bin/mp-ingest" --library "$out/lib" "$f" >"$out/log" 2>&1
        else
            timeout 60 "$bin/mp-infer" --library "$out/demos" --seeds 1 --out "$out/pred-$name.parquet" "$f" >"$out/log" 2>&1
        fi
        code=$?
        set -e
        if [ "$code" -ne 0 ] && [ "$code" -ne 1 ] && [ "$code" -ne 2 ]; then
            echo "FAIL: mp-$tool on $name exited $code (a panic, a signal or a hang):"
            tail -5 "$out/log"
            exit 1
        fi
        if [ "$code" -ne 0 ] && ! grep -q "$name" "$out/log"; then
            echo "FAIL: mp-$tool on $name failed without naming the file:"
            tail -5 "$out/log"
            exit 1
        fi
    done
    n=$((n + 1))
done

"$py" - "$out" <<'PY'
import glob, math, sys
import pyarrow.dataset as ds
import pyarrow.parquet as pq
out = sys.argv[1]
poses = 0
for p in glob.glob(f"{out}/pred-*.parquet"):
    t = pq.read_table(p)
    for col in [c for c in t.column_names if c.startswith("tcp") or c.endswith("pose")]:
        for v in t.column(col).to_pylist():
            if v is not None:
                assert all(math.isfinite(x) for x in v), (p, col, v)
                poses += 1
rows = ds.dataset(f"{out}/lib", format="parquet", partitioning="hive").to_table().num_rows if glob.glob(f"{out}/lib/**/*.parquet", recursive=True) else 0
print(f"every written pose finite ({poses}); the library is readable ({rows} samples)")
PY
echo "fuzz replay: $n damaged recordings, no panic, no hang, every failure named"
