#!/usr/bin/env python3
"""How far one physics run's success is from its neighbours': each episode's
predicted keyframes executed again under small perturbations.

A benchmark of eight episodes per task scores each prediction once, and on a
knife edge (policy-dev's peg in the old, independent-fingered hand, which
forgives about 0.15 mm across the jaws at the pick) one run's outcome says
little about the prediction: two predictions 0.1 mm apart can go in and fall
over. This script runs every episode's steps again with one small rigid
offset, the same for pick, preplace and place (the policy's place is the
object's motion times the pick, so an error in the pick moves the place
with it; one offset per draw for every step and episode), and reports
the share of draws that succeed. Draw 0 is the prediction itself, the
scorer's own outcome, so N draws are the prediction and N-1 offsets.

    $VENV/bin/python infer/bench/policy_dev_jitter.py --data ../shared/policy-dev \\
        --task peg-in-hole --draws 40 --mm 0.05 --deg 0.05 expert run/pred.csv ...

Run it with the scorer's venv (pybullet, numpy, scipy); `--data` names a
directory in policy-dev's layout (its `scorer/` is imported from there, or
from ../policy-dev beside it). A source is a prediction CSV in the
scorer's format or `expert` for the recorded keyframes. Per source: the
mean share over episodes, then each episode's count (`*` where draw 0 failed;
an episode the CSV lacks counts as failed and is named on stderr).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
from pathlib import Path

import numpy as np


def scorer_dir(data: Path) -> Path:
    for d in (data / "scorer", data.parent / "policy-dev" / "scorer"):
        if (d / "execute.py").exists():
            return d
    sys.exit(f"{data}: no scorer/execute.py here or in ../policy-dev beside it")


def offset(rng, mm, deg, C):
    a = np.radians(rng.normal(0.0, deg, 3))
    T = np.array(C.rotz(a[2]) @ C.roty(a[1]) @ C.rotx(a[0]), dtype=float)
    T[:3, 3] = rng.normal(0.0, mm / 1e3, 3)
    return T


def run(job):
    data, scorer, ep, poses, draw, mm, deg = job
    if scorer not in sys.path:
        sys.path.insert(0, scorer)
    import common as C
    import execute as E

    gt = json.load(open(Path(data) / "episodes" / f"{ep}.gt.json"))
    # The offset depends on the draw alone: every source, episode and scale
    # meets the same draws, so two predictions compare draw for draw.
    d = np.eye(4) if draw == 0 else offset(np.random.default_rng(1000 + draw), mm, deg, C)
    moved = {k: {ph: np.asarray(T) @ d for ph, T in st.items()} for k, st in poses.items()}
    return ep, draw, bool(E.execute(gt, moved)["success"])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--draws", type=int, default=40,
                    help="draws per episode, draw 0 (the prediction itself) included")
    ap.add_argument("--mm", type=float, default=0.05, help="offset's standard deviation per axis, mm")
    ap.add_argument("--deg", type=float, default=0.05, help="turn's standard deviation per axis, degrees")
    ap.add_argument("--jobs", type=int, default=min(2, len(os.sched_getaffinity(0))),
                    help="worker processes (default: 2 or the cores available, as the scorer)")
    ap.add_argument("sources", nargs="+", help="prediction CSVs, or 'expert'")
    args = ap.parse_args()
    if args.draws < 1 or args.jobs < 1:
        sys.exit("--draws and --jobs must be at least 1")
    data = args.data.resolve()
    scorer = scorer_dir(data)
    sys.path.insert(0, str(scorer))
    import execute as E
    import score as S

    eps = []
    try:
        lines = open(data / "episodes.csv").read().splitlines()[1:]
    except OSError as e:
        sys.exit(f"{data / 'episodes.csv'}: {e}")
    for line in lines:
        ep = line.split(",")[0]
        if ep.startswith(args.task + "/test-"):
            eps.append(ep)
    if not eps:
        sys.exit(f"{data}: no test episodes of '{args.task}'")
    for src in args.sources:
        try:
            if src == "expert":
                preds = {ep: E.expert_poses(json.load(open(data / "episodes" / f"{ep}.gt.json"))) for ep in eps}
            else:
                preds = S.read_csv(src)
        except (OSError, ValueError) as e:
            sys.exit(f"{src}: {e}")
        missing = [ep for ep in eps if ep not in preds]
        if missing:
            print(f"{src}: no prediction for {', '.join(missing)} (counted as failed)", file=sys.stderr)
        jobs = [(str(data), str(scorer), ep, preds[ep], j, args.mm, args.deg)
                for ep in eps if ep in preds for j in range(args.draws)]
        with mp.Pool(args.jobs) as pool:
            res = pool.map(run, jobs, chunksize=1)
        shares, cells = [], []
        for ep in eps:
            r = [ok for e, _, ok in res if e == ep]
            first = [ok for e, j, ok in res if e == ep and j == 0]
            shares.append(sum(r) / len(r) if r else 0.0)
            name = ep.split("-")[-1]
            cells.append(f"{name}:missing" if not r else f"{name}:{sum(r)}/{len(r)}{'' if first[0] else '*'}")
        print(f"{src}  {100 * sum(shares) / len(eps):5.1f} %  " + " ".join(cells), flush=True)


if __name__ == "__main__":
    main()
