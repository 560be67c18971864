"""Checks .rrd files written by mp-infer --rerun and mp-viz library with the
real Rerun SDK: `rerun rrd verify` accepts them, and RrdReader finds the
expected entities with the expected point counts (from the library itself,
read with pyarrow).

Beyond the points: the blueprint sent from Rust (its views by name), a
Pinhole, Image, DepthImage and SegmentationImage per camera per step, the
masks' AnnotationContext, the grippers' labelled outlines, the candidates
table naming the library's demos with the winner starred; and the library
recording's camera frames of each demo step.

usage: check_rrd.py LIBRARY_DIR INFERENCE.rrd LIBRARY.rrd
                    [TWO_STEP_LIBRARY TWO_STEP.rrd MAX_MB [NO_SOURCE.rrd
                    [NO_MASKS.rrd [INSPECTION.rrd [MASKED_INSPECTION.rrd]]]]]
"""

import os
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


def logged(path):
    """{entity path: {archetype:component column: rows with a value}}."""
    out = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" not in name:
                continue
            values = [v for v in batch.column(name).to_pylist() if v is not None and v != []]
            e = out.setdefault(chunk.entity_path, {})
            e[name] = e.get(name, []) + values
    return out


def views(path):
    """{display name: class} of the views in the file's blueprint."""
    r = RrdReader(path)
    bps = r.blueprints()
    assert bps, f"{path}: no blueprint"
    names, classes = {}, {}
    for chunk in r.store(store=bps[0]).stream().to_chunks():
        b = chunk.to_record_batch()
        for n in b.schema.names:
            if n.endswith("ViewBlueprint:display_name"):
                names[chunk.entity_path] = b.column(n).to_pylist()[0][0]
            if n.endswith("ViewBlueprint:class_identifier"):
                classes[chunk.entity_path] = b.column(n).to_pylist()[0][0]
    return {names[k]: classes.get(k) for k in names}


def texts(columns, entity, column):
    return [t for v in columns.get(entity, {}).get(column, []) for t in (v if isinstance(v, list) else [v])]


def check_cameras(columns, base, steps, where):
    """Every camera under `base` has its four archetypes once per step."""
    cams = sorted({e.split("/")[len(base.split("/"))] for e in columns if e.startswith(base + "/") and e.endswith("/image")})
    assert cams, f"{where}: no cameras under {base}"
    for c in cams:
        img = f"{base}/{c}/image"
        for entity, column in [
            (img, "Pinhole:image_from_camera"),
            (img + "/rgb", "Image:buffer"),
            (img + "/depth", "DepthImage:buffer"),
            (img + "/mask", "SegmentationImage:buffer"),
        ]:
            n = len(columns.get(entity, {}).get(column, []))
            assert n == steps, f"{where}: {entity} {column}: {n} rows for {steps} step(s)"
    return cams


def check_inference(path, rows, steps):
    columns = logged(path)
    cams = check_cameras(columns, "/world/cameras", steps, path)
    v = views(path)
    for name, cls in [("match: observed parts over the demo's P_ab", "3D"), ("candidates", "TextDocument"), ("log", "TextLog")]:
        assert v.get(name) == cls, (name, v)
    assert any(n.startswith("scene") and c == "3D" for n, c in v.items()), v
    for c in cams:
        assert v.get(c) == "2D" and v.get(f"{c} depth") == "2D", (c, v)
    # The masks' legend names the recording's parts; background is clear.
    ctx = str(columns["/world"].get("AnnotationContext:context"))
    assert "background" in ctx and "gripper" in ctx, ctx[:300]
    # Predicted and expert grippers: outlines labelled with their phase.
    labels = texts(columns, "/world/predicted/pick/gripper", "LineStrips3D:labels")
    assert labels and all(l.startswith("predicted pick") for l in labels), labels
    assert texts(columns, "/world/expert/place/gripper", "LineStrips3D:labels"), "no expert outline"
    assert any(e.startswith("/world/scene/removed/") for e in columns), "no removed points"
    # The candidates: every demo tried, by the library's episode id, one starred per phase.
    docs = texts(columns, "/candidates", "TextDocument:text")
    assert len(docs) == steps, (len(docs), steps)
    demos = {r["episode"] for r in rows}
    for d in docs:
        assert d.count("★") == 3, d
        assert any(e in d for e in demos), (d, demos)
    return cams


def entities(path):
    return {c.entity_path for c in RrdReader(path).stream().to_chunks()}


def slug(s):
    return re.sub(r"[^A-Za-z0-9-]", "_", s)


def library_rows(library):
    return ds.dataset(library, format="parquet", partitioning="hive").to_table().to_pylist()


def main(library, inference_rrd, library_rrd, *extra):
    verify(inference_rrd)
    verify(library_rrd)
    rows = library_rows(library)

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
        "/world/expert/pick", "/fitness/pick", "/candidates", "/log",
    ]:
        assert e in names, (e, sorted(names))
    pts = points_per_entity(inference_rrd)
    demo_b = {len(r["b_points"]) for r in rows}
    assert set(pts["/world/match/demo_b"]) - {0} <= demo_b, (pts["/world/match/demo_b"], demo_b)
    assert all(n > 50 for n in pts["/world/scene/object"]), pts["/world/scene/object"]
    cams = check_inference(inference_rrd, rows, 1)

    # The library: each demo step's frames beside its samples.
    lib_columns = logged(library_rrd)
    demo_steps = {(r["source"], r["step"]) for r in rows}
    tasks = {slug(r["task"]) for r in rows}
    for t in tasks:
        for step in {s for _, s in demo_steps}:
            check_cameras(lib_columns, f"/cameras/{t}/step{step}", len({src for src, s in demo_steps if s == step}), library_rrd)
    lv = views(library_rrd)
    assert lv.get("demo sample P_ab") == "3D" and any(n.startswith("step 1 ") for n in lv), lv
    print(
        f"rrd: both files verified; {len(want)} library entities with exact point counts and the frames of "
        f"{len(demo_steps)} demo step(s); {len(names)} inference entities: cameras {', '.join(cams)} with "
        f"pinhole, colour, depth and mask, labelled grippers and candidates, a blueprint of {len(views(inference_rrd))} views"
    )
    if len(extra) >= 3:
        two_lib, two, max_mb = extra[0], extra[1], float(extra[2])
        verify(two)
        check_inference(two, library_rows(two_lib), 2)
        mb = os.path.getsize(two) / 1e6
        assert mb < max_mb, f"{two}: {mb:.2f} MB, over the stated {max_mb} MB"
        print(f"rrd: a two-step episode's recording (every camera at both steps) is {mb:.2f} MB (limit {max_mb} MB)")
    if len(extra) >= 4:
        lines = texts(logged(extra[3]), "/log", "TextLog:text")
        assert any("not at hand" in l for l in lines), lines[:5]
        print("rrd: a library whose recordings are gone says so in its log")
    if len(extra) >= 5:
        nm = extra[4]
        verify(nm)
        pts = points_per_entity(nm)
        parts = {e: c for e, c in pts.items() if e.startswith("/world/scene/instances/")}
        assert len(parts) >= 2 and all(max(c) > 50 for c in parts.values()), parts
        assert "/world/scene/table" in pts and "/world/scene/gripper_points" in pts, sorted(pts)
        lines = texts(logged(nm), "/log", "TextLog:text")
        chosen = [l for l in lines if "object = instance" in l and "placement = instance" in l]
        assert chosen, lines[:5]
        # Its cameras' masks carry the instances' ids.
        columns = logged(nm)
        ids = set()
        for e, cols in columns.items():
            if e.startswith("/world/cameras/") and e.endswith("/image/mask"):
                for row in cols["SegmentationImage:buffer"]:
                    raw = bytes(row[0])
                    ids |= {int.from_bytes(raw[i:i + 2], "little") for i in range(0, len(raw), 2)}
        shown = {int(e.rsplit("/", 1)[1]) for e in parts}
        assert ids - {0} and ids - {0} <= shown, (ids, shown)
        print(f"rrd: a log without masks shows {len(parts)} instances, the plane and gripper points, and its choice ({chosen[0].split(': ', 1)[1]})")
    if len(extra) >= 6:
        # mp-ingest --inspect --rerun: the instances in the world and the
        # same ids in every camera's mask, one tick per input.
        ins = extra[5]
        verify(ins)
        pts = points_per_entity(ins)
        parts = {e.rsplit("/", 1)[1] for e, c in pts.items() if e.startswith("/world/scene/instances/") and max(c) > 50}
        assert len(parts) >= 2, sorted(pts)
        columns = logged(ins)
        cams = check_cameras(columns, "/world/cameras", 1, ins)
        ids = set()
        for c in cams:
            # Each row holds one buffer, a list of its bytes.
            for row in columns[f"/world/cameras/{c}/image/mask"]["SegmentationImage:buffer"]:
                raw = bytes(row[0])
                ids |= {int.from_bytes(raw[i:i + 2], "little") for i in range(0, len(raw), 2)}
        instances = {int(p) for p in parts}
        assert instances <= ids and ids - {0} <= {int(e.rsplit("/", 1)[1]) for e in pts if e.startswith("/world/scene/instances/")}, (ids, instances)
        ctx = str(columns["/world/cameras"].get("AnnotationContext:context"))
        assert all(f"instance {i}" in ctx for i in instances), ctx[:300]
        v = views(ins)
        assert v.get("instances") == "TextLog" and any(n.startswith("scene") and c == "3D" for n, c in v.items()), v
        lines = texts(columns, "/log", "TextLog:text")
        assert sum(": #" in l for l in lines) >= len(parts), lines[:5]
        print(f"rrd: an inspection shows {len(parts)} instances in the world and the same ids in {len(cams)} cameras' masks")
    if len(extra) >= 7:
        # A masked recording inspected: its cameras, its own masks, and the
        # legend naming them from its /labels.
        ins = extra[6]
        verify(ins)
        columns = logged(ins)
        cams = check_cameras(columns, "/world/cameras", 1, ins)
        ctx = str(columns["/world/cameras"].get("AnnotationContext:context"))
        assert "gripper" in ctx and "background" in ctx, ctx[:300]
        assert not any(e.startswith("/world/scene/instances/") for e in columns), sorted(columns)
        print(f"rrd: a masked inspection shows {len(cams)} cameras with their masks named by the recording's labels")


if __name__ == "__main__":
    main(*sys.argv[1:])
