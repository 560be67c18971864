#!/usr/bin/env bash
# Kills mp-ingest with SIGKILL at random moments, KILLS times (default 50),
# while it ingests a batch into one library. After every kill the library
# must be readable by pyarrow as it is (no half-written file, no stale lock
# stopping the next run), and a last run to completion must hold every
# sample exactly once.
#
# usage: tests/fuzz/kill_ingest.sh BIN_DIR PYTHON
set -euo pipefail
cd "$(dirname "$0")/../.."
bin="$1"
py="$2"
kills="${KILLS:-50}"
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT

"$bin/mp-datasets" generate --task phone-on-base --episodes 6 --seed 70 --width 160 --height 128 --out "$out/s" >/dev/null

check='
import sys
import pyarrow.dataset as ds
from pathlib import Path
root = Path(sys.argv[1])
files = list(root.rglob("*.parquet"))
rows = ds.dataset(str(root), format="parquet", partitioning="hive").to_table() if files else None
n = 0 if rows is None else rows.num_rows
keys = set() if rows is None else set(zip(rows.column("source_hash").to_pylist(), rows.column("step").to_pylist(), rows.column("phase").to_pylist()))
assert n == len(keys), f"duplicate samples: {n} rows, {len(keys)} distinct"
want = int(sys.argv[2]) if len(sys.argv) > 2 else None
assert want is None or n == want, (n, want)
print(n)
'
# How long a whole run takes: the kills land anywhere in it.
t0=$(date +%s%N)
"$bin/mp-ingest" --library "$out/timing" "$out"/s/*.mcap >/dev/null 2>&1
ms=$(( ($(date +%s%N) - t0) / 1000000 ))
RANDOM=7
mid=0
for k in $(seq "$kills"); do
    "$bin/mp-ingest" --library "$out/lib" "$out"/s/*.mcap >/dev/null 2>&1 &
    pid=$!
    # Before the lock, mid-session, mid-write, around the rename.
    at=$((RANDOM % (ms + 1)))
    sleep "$(printf '%d.%03d' $((at / 1000)) $((at % 1000)))"
    kill -9 "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
    n=$("$py" -c "$check" "$out/lib")
    printf '\rkill %d/%d at %d of %d ms: library readable, %d samples ' "$k" "$kills" "$at" "$ms" "$n"
    if [ "$n" -lt 18 ]; then
        mid=$((mid + 1))
    else
        # Complete before the kill: start over, so the next kills land
        # in the middle of the work again.
        rm -rf "$out/lib"
    fi
done
echo
[ "$mid" -ge $((kills / 2)) ] || { echo "FAIL: only $mid of $kills kills landed before the batch was complete"; exit 1; }
timeout 120 "$bin/mp-ingest" --library "$out/lib" "$out"/s/*.mcap >/dev/null 2>&1
n=$("$py" -c "$check" "$out/lib" 18)
echo "kill -9 x $kills ($mid mid-batch): the library stayed readable; a last run completed it with $n samples, none twice"
