#!/usr/bin/env python3
"""How far the front end's clouds are from the true surfaces, per part and camera.

    MP_DUMP_CLOUDS=DUMP mp-ingest --dry-run --library /tmp/x SESSIONS...
    python infer/bench/stereo_truth.py DATA DUMP [--csv OUT]

DATA is a policy-dev-style tree (episodes/<task>/<ep>.mcap beside <ep>.gt.json, and the
physics scorer in ../policy-dev/scorer, whose meshes give the true surfaces). For each
dumped cloud (`<task>_<episode>-o<k>-id<instance>-<camera|all>.ply`, observation k = step
k + 1's start) it prints the distance of the cloud's points to the true surface (median and
95th percentile, mm) and the share of the true surface's samples within 4 mm of the cloud
(coverage; a side no camera of the rig sees counts against it alike for every build, so
compare builds, not the number with 1).
"""
import argparse, collections, glob, json, os, re, sys

import numpy as np
from scipy.spatial import cKDTree


def read_ply(path):
    with open(path) as f:
        n = 0
        for line in f:
            if line.startswith("element vertex"):
                n = int(line.split()[2])
            if line.startswith("end_header"):
                break
        rows = [f.readline().split()[:3] for _ in range(n)]
    return np.asarray(rows, dtype=float).reshape(-1, 3)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("dump")
    ap.add_argument("--csv")
    ap.add_argument("--reach", type=float, default=0.004)
    a = ap.parse_args()
    scorer = os.path.join(a.data, "..", "policy-dev", "scorer")
    if not os.path.isdir(scorer):
        scorer = os.path.join(a.data, "scorer")
    sys.path.insert(0, scorer)
    import pybullet as p
    import common

    cid = common.connect()
    truth_cache = {}

    def truth(task, ep, k, iid):
        key = (task, ep, k, iid)
        if key in truth_cache:
            return truth_cache[key]
        gt = json.load(open(os.path.join(a.data, "episodes", task, ep + ".gt.json")))
        obj = [o for o in gt["objects"] if o["instance_id"] == iid]
        if not obj or k >= len(gt["steps"]):
            truth_cache[key] = None
            return None
        o = obj[0]
        pose = gt["steps"][k]["scene_at_start"].get(o["name"])
        if pose is None:
            truth_cache[key] = None
            return None
        spec = dict(o["spec"])
        spec["pose"] = pose
        spec["static"] = True
        body = common.spawn(cid, spec)
        pts = common.surface_points_world(cid, body, n=40000)
        p.removeBody(body.id, physicsClientId=cid)
        truth_cache[key] = (o["name"], pts)
        return truth_cache[key]

    rx = re.compile(r"(.+?)_(.+)-o(\d+)-id(\d+)-(.+)\.ply$")
    rows = []
    for path in sorted(glob.glob(os.path.join(a.dump, "*.ply"))):
        m = rx.match(os.path.basename(path))
        if not m:
            continue
        task, ep, k, iid, who = m.group(1), m.group(2), int(m.group(3)), int(m.group(4)), m.group(5)
        t = truth(task, ep, k, iid)
        if t is None:
            continue
        name, surf = t
        cloud = read_ply(path)
        if len(cloud) == 0:
            continue
        d, _ = cKDTree(surf).query(cloud)
        # Coverage: true samples within reach of the cloud.
        dc, _ = cKDTree(cloud).query(surf)
        rows.append(dict(task=task, episode=ep, obs=k, part=name, camera=who, points=len(cloud),
                         median_mm=1e3 * float(np.median(d)), p95_mm=1e3 * float(np.percentile(d, 95)),
                         coverage=float(np.mean(dc <= a.reach))))
    if not rows:
        print("no dumped clouds matched", file=sys.stderr)
        return 1
    agg = collections.defaultdict(list)
    for r in rows:
        agg[(r["task"], r["part"], r["camera"])].append(r)
    print(f"{'task':<15} {'part':<10} {'camera':<7} {'n':>3} {'median mm':>9} {'p95 mm':>7} {'coverage':>8}")
    for (task, part, cam), rs in sorted(agg.items()):
        print(f"{task:<15} {part:<10} {cam:<7} {len(rs):>3} {np.mean([r['median_mm'] for r in rs]):>9.2f} "
              f"{np.mean([r['p95_mm'] for r in rs]):>7.2f} {np.mean([r['coverage'] for r in rs]):>8.3f}")
    if a.csv:
        import csv
        with open(a.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
