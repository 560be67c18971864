"""Checks .rrd files written by mp-infer --rerun and mp-viz library with the
real Rerun SDK: `rerun rrd verify` accepts them, and RrdReader finds the
expected entities with the expected point counts (from the library itself,
read with pyarrow).

usage: check_rrd.py LIBRARY_DIR INFERENCE.rrd LIBRARY.rrd
"""

import re
import subprocess
import sys

import pyarrow.dataset as ds
from rerun.experimental import RrdReader


def verify(path):
    r = subprocess.run(["rerun", "rrd", "verify", path], capture_output=True, text=True)
    text = r.stdout + r.stderr
    # "0 files verified" is what it says of a file that is not an RRD at all.
    assert r.returncode == 0 and "1 file verified without error" in text, text


def points_per_entity(path):
    """{entity path: [point count of each logged row]} for Points3D entities."""
    out = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith("Points3D:positions"):
                col = batch.column(name)
                counts = [len(v) if v is not None else 0 for v in col.to_pylist()]
                out.setdefault(chunk.entity_path, []).extend(counts)
    return out


def entities(path):
    return {c.entity_path for c in RrdReader(path).stream().to_chunks()}


def slug(s):
    return re.sub(r"[^A-Za-z0-9-]", "_", s)


def main(library, inference_rrd, library_rrd):
    verify(inference_rrd)
    verify(library_rrd)
    rows = ds.dataset(library, format="parquet", partitioning="hive").to_table().to_pylist()

    # The library recording: every sample's parts, point for point.
    got = points_per_entity(library_rrd)
    want = {}
    for r in rows:
        base = f"/world/{slug(r['task'])}/{slug(r['key'])}"
        want.setdefault(base + "/part_a", []).append(len(r["a_points"]))
        want.setdefault(base + "/part_b", []).append(len(r["b_points"]))
    for e, counts in want.items():
        assert sorted(got.get(e, [])) == sorted(counts), (e, got.get(e), counts)

    # The inference recording: the scene, the match and the predictions.
    names = entities(inference_rrd)
    for e in [
        "/world", "/world/scene/object", "/world/scene/placement", "/world/match/demo_a",
        "/world/match/demo_b", "/world/match/observed_a", "/world/match/observed_b",
        "/world/predicted/pick", "/world/predicted/pick/gripper", "/world/predicted/place",
        "/world/expert/pick", "/fitness/pick", "/candidates/place", "/log",
    ]:
        assert e in names, (e, sorted(names))
    pts = points_per_entity(inference_rrd)
    gripper = {len(r["a_points"]) for r in rows if r["phase"] == "pick"}
    assert set(pts["/world/predicted/pick/gripper"]) <= gripper, (pts["/world/predicted/pick/gripper"], gripper)
    demo_b = {len(r["b_points"]) for r in rows}
    assert set(pts["/world/match/demo_b"]) - {0} <= demo_b, (pts["/world/match/demo_b"], demo_b)
    assert all(n > 50 for n in pts["/world/scene/object"]), pts["/world/scene/object"]
    print(
        f"rrd: both files verified; {len(want)} library entities with exact point counts; "
        f"{len(names)} inference entities, gripper drawn with {sorted(gripper)} points"
    )


if __name__ == "__main__":
    main(*sys.argv[1:4])
