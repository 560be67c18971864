"""Open3D's FPFH + RANSAC + multi-scale colored ICP on a pairs.json set,
with the same parameters as matchpolicy's defaults (see docs/registration.md, "The
registration engine"), timed per pair from loaded clouds to final pose.

usage: python open3d_registration.py PAIRS_DIR [--voxel 0.004]
           [--lambda-geometric 0.968] [--results RESULTS.json]
Reads either pairs.json format (the project's own list, or the foreign
development set's {"pairs": [...]}). Prints one JSON object: per-pair
errors and times, and a summary; --results also writes the transforms in
score_pairs.py's format, which `registration-bench --score` judges with the
same symmetry-aware scorer as our own results.
"""
import argparse
import json
import sys
import time

import numpy as np
import open3d as o3d


def errors(truth, est):
    d = truth @ np.linalg.inv(est)
    te = float(np.linalg.norm(d[:3, 3]))
    c = (np.trace(d[:3, :3]) - 1.0) / 2.0
    re = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return te, re


def prepare(pcd, v):
    down = pcd.voxel_down_sample(v)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
    return down


def register(src, tgt, v, lam):
    reg = o3d.pipelines.registration
    s, t = prepare(src, v), prepare(tgt, v)
    fs = reg.compute_fpfh_feature(s, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
    ft = reg.compute_fpfh_feature(t, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
    d = 1.5 * v
    g = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, True, d,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    pose = g.transformation
    for f, dist, iters in [(2.0, 3 * v, 30), (1.0, 1.5 * v, 20), (0.5, 0.75 * v, 15)]:
        ls, lt = prepare(src, f * v), prepare(tgt, f * v)
        try:
            r = reg.registration_colored_icp(
                ls, lt, dist, pose,
                reg.TransformationEstimationForColoredICP(lambda_geometric=lam),
                reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iters))
            pose = r.transformation
        except RuntimeError:
            pass
    return pose


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pairs")
    ap.add_argument("--voxel", type=float, default=0.004)
    ap.add_argument("--max-rotation-deg", type=float, default=1.0)
    ap.add_argument("--max-translation", type=float, default=0.002)
    ap.add_argument("--lambda-geometric", type=float, default=0.968,
                    help="colored ICP's geometric weight; 1 = geometry only")
    ap.add_argument("--results", help="write transforms as score_pairs.py reads them")
    a = ap.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    manifest = json.load(open(f"{a.pairs}/pairs.json"))
    if isinstance(manifest, dict):  # the foreign set: id, gt
        manifest = [{"name": e["id"], "source": e["source"], "target": e["target"], "transform": e["gt"]}
                    for e in manifest["pairs"]]
    rows, ok, total_ms, results = [], 0, 0.0, []
    for e in manifest:
        src = o3d.io.read_point_cloud(f"{a.pairs}/{e['source']}")
        tgt = o3d.io.read_point_cloud(f"{a.pairs}/{e['target']}")
        t0 = time.perf_counter()
        pose = register(src, tgt, a.voxel, a.lambda_geometric)
        ms = (time.perf_counter() - t0) * 1e3
        te, re = errors(np.array(e["transform"]), np.asarray(pose))
        success = re < a.max_rotation_deg and te < a.max_translation
        ok += success
        total_ms += ms
        rows.append({"pair": e["name"], "rotation_deg": re, "translation_m": te, "ms": ms, "success": success})
        results.append({"id": e["name"], "T": np.asarray(pose).tolist(), "ms": ms})
    if a.results:
        json.dump({"results": results}, open(a.results, "w"))
    n = max(len(rows), 1)
    json.dump({"pairs": rows, "summary": {"pairs": len(rows), "success": ok, "success_rate": ok / n,
                                          "mean_ms": total_ms / n,
                                          "median_ms": float(np.median([r["ms"] for r in rows])) if rows else 0.0,
                                          "lambda_geometric": a.lambda_geometric,
                                          "open3d": o3d.__version__}}, sys.stdout)
    print()


if __name__ == "__main__":
    main()
