#!/usr/bin/env bash
# Seeds for the cargo-fuzz targets (tests/fuzz/targets): small generated
# sessions in each envelope we read, PLY files in each format, and library
# and predictions Parquet files (ours, and pyarrow's with its defaults).
# With MCAP_CONFORMANCE=DIR (tests/conformance/data of foxglove/mcap), its
# .mcap files seed the session target too.
#
# usage: tests/fuzz/make_seeds.sh BIN_DIR PYTHON OUT_DIR
set -euo pipefail
bin="$1"; py="$2"; out="$3"
mkdir -p "$out"/{session,ply,library}
work="$(mktemp -d)"; trap 'rm -rf "$work"' EXIT
small=(--episodes 1 --cameras 1 --width 128 --height 128)
"$bin/mp-datasets" generate --task stack-blocks "${small[@]}" --out "$work/raw" 2>/dev/null
"$bin/mp-datasets" generate --task phone-on-base "${small[@]}" --compressed --out "$work/compressed" 2>/dev/null
"$bin/mp-datasets" generate --task slide-roll "${small[@]}" --foxglove --out "$work/foxglove" 2>/dev/null
"$bin/mp-datasets" generate --task plug-charger "${small[@]}" --keyframes --depth 32FC1 --mask16 --uncompressed --out "$work/annotated" 2>/dev/null
for d in raw compressed foxglove annotated; do cp "$work/$d"/*.mcap "$out/session/$d.mcap"; done
if [ -n "${MCAP_CONFORMANCE:-}" ]; then
    find "$MCAP_CONFORMANCE" -name '*.mcap' -exec cp {} "$out/session/" \;
fi
"$bin/mp-ingest" --library "$work/lib" "$work/raw"/*.mcap >/dev/null 2>&1
cp "$(find "$work/lib" -name '*.parquet' | head -1)" "$out/library/samples.parquet"
"$bin/mp-infer" --library "$work/lib" --seeds 1 --out "$out/library/predictions.parquet" "$work/raw"/*.mcap >/dev/null 2>&1
"$py" - "$out" <<'PY'
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

out = Path(sys.argv[1])
# pyarrow's defaults (snappy, its own page layout) for both schemas.
for name in ("samples", "predictions"):
    pq.write_table(pq.read_table(out / "library" / f"{name}.parquet"), out / "library" / f"{name}-pyarrow.parquet")
rng = np.random.default_rng(0)
pts = rng.random((6, 3)).astype("<f4")
rgb = (rng.random((6, 3)) * 255).astype("u1")
faces = [(0, 1, 2), (2, 3, 4)]
head = "ply\nformat {fmt} 1.0\ncomment seed\nelement vertex 6\nproperty float x\nproperty float y\nproperty float z\n" \
       "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
ascii = head.format(fmt="ascii") + "".join(
    f"{p[0]} {p[1]} {p[2]} {c[0]} {c[1]} {c[2]}\n" for p, c in zip(pts, rgb)
) + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
(out / "ply" / "ascii.ply").write_text(ascii)
for fmt, order in (("binary_little_endian", "<"), ("binary_big_endian", ">")):
    body = b"".join(p.astype(order + "f4").tobytes() + c.tobytes() for p, c in zip(pts, rgb))
    body += b"".join(bytes([3]) + np.array(f, order + "i4").tobytes() for f in faces)
    (out / "ply" / f"{fmt}.ply").write_bytes(head.format(fmt=fmt).encode() + body)
normals = "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\n" \
          "property float nx\nproperty float ny\nproperty float nz\nend_header\n0 0 0 0 0 1\n1 1 1 0 1 0\n"
(out / "ply" / "normals.ply").write_text(normals)
PY
echo "seeds: $(ls "$out/session" | wc -l) sessions, $(ls "$out/ply" | wc -l) PLY, $(ls "$out/library" | wc -l) Parquet in $out"
