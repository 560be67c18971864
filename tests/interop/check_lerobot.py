"""A LeRobot v3.0 export (mp-export lerobot), checked against the sessions.

usage: check_lerobot.py DATASET MP_INGEST SESSION... [--profile P] [--lerobot]

- Layout and schema, read with pyarrow and pandas as LeRobot reads them:
  info.json totals, the tasks table's pandas index, the episodes table's
  row ranges and statistics, the data files' column types.
- Frames: timestamps exactly frame_index / fps, global indices
  contiguous, action = the next frame's state, every image a PNG of the
  size info.json states.
- Against `mp-ingest --inspect` of each session: the cameras and their
  resolution, the number of frames (duration x fps), and the keyframes:
  one frame flagged per keyframe, its phase, and the next-keyframe pose
  of the frames before it equal to the TCP inspect reports.
- With --lerobot: the dataset opened by the real reader,
  `LeRobotDataset(repo_id, root=DATASET)` offline, and its items compared
  with the Parquet rows (states, actions, task strings, images as tensors).
"""

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

PHASES = ["approach", "pick", "preplace", "place"]


def fail(msg):
    print(f"check_lerobot: FAIL: {msg}")
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)


def inspect(ingest, session, profile):
    extra = ["--profile", profile] if profile else []
    out = subprocess.run([ingest, "--inspect", *extra, session], capture_output=True, text=True, check=True).stdout
    cams = dict(re.findall(r"^    (\S+)\s+(\d+x\d+) fx", out, re.M))
    dur = float(re.search(r"duration ([\d.]+) s", out).group(1))
    kfs = [
        (int(s), ph, float(t), np.array([float(x), float(y), float(z)]))
        for s, ph, t, x, y, z in re.findall(
            r"step (\d+) (\w+)\s+t =\s+([\d.]+) s\s+tcp = \(([-+\d.]+), ([-+\d.]+), ([-+\d.]+)\)", out
        )
    ]
    return cams, dur, kfs


def main():
    args = [a for a in sys.argv[1:] if a != "--lerobot"]
    real = "--lerobot" in sys.argv
    profile = None
    if "--profile" in args:
        at = args.index("--profile")
        profile = args[at + 1]
        del args[at : at + 2]
    root, ingest, sessions = Path(args[0]), args[1], args[2:]
    info = json.loads((root / "meta/info.json").read_text())
    check(info["codebase_version"] == "v3.0", f"codebase_version {info['codebase_version']}")
    fps = info["fps"]
    check(isinstance(fps, int) and fps > 0, f"fps {fps!r}")
    feats = info["features"]
    for k in ["observation.state", "action", "keyframe.phase", "keyframe.next_pose", "keyframe.is_keyframe",
              "timestamp", "frame_index", "episode_index", "index", "task_index"]:
        check(k in feats and {"dtype", "shape", "names"} <= set(feats[k]), f"feature {k}: {feats.get(k)}")
        check("/" not in k, f"feature {k} has a slash")
    check(feats["keyframe.phase"]["names"] == PHASES, f"phase names {feats['keyframe.phase']['names']}")
    images = sorted(k for k, v in feats.items() if v["dtype"] == "image")
    check(images, "no image feature")

    # The tasks table as LeRobot reads it: pandas, indexed by the task.
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    check(tasks.index.name == "task", f"tasks index {tasks.index.name!r}")
    check(list(tasks["task_index"]) == list(range(len(tasks))), "task_index not 0..n")
    check(len(tasks) == info["total_tasks"], "total_tasks")

    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    check(len(eps) == info["total_episodes"] == len(sessions), f"{len(eps)} episodes for {len(sessions)} sessions")
    check(info["splits"] == {"train": f"0:{len(eps)}"}, f"splits {info['splits']}")
    total = 0
    stats = json.loads((root / "meta/stats.json").read_text())
    for key in feats:
        for s in ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]:
            check(s in stats.get(key, {}), f"stats.json {key}/{s}")
    for img in images:
        check(np.array(stats[img]["mean"]).shape == (3, 1, 1), f"{img} stats shape")
        check(0.0 <= np.min(stats[img]["min"]) and np.max(stats[img]["max"]) <= 1.0, f"{img} stats not in [0, 1]")

    for e, session in zip(eps, sessions):
        n = e["length"]
        check(e["dataset_from_index"] == total and e["dataset_to_index"] == total + n, f"episode {e['episode_index']} range")
        path = root / info["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
        t = pq.read_table(path)
        sch = t.schema
        check(sch.field("observation.state").type == pa.list_(pa.float32(), 8), f"state type {sch.field('observation.state').type}")
        check(sch.field("timestamp").type == pa.float32(), "timestamp type")
        for img in images:
            check(sch.field(img).type == pa.struct([("bytes", pa.binary()), ("path", pa.string())]), f"{img} type")
        rows = t.to_pydict()
        check(len(rows["index"]) == n, f"episode {e['episode_index']}: {len(rows['index'])} rows, length {n}")
        check(rows["index"] == list(range(total, total + n)), "global index not contiguous")
        check(rows["frame_index"] == list(range(n)), "frame_index")
        check(np.array_equal(np.array(rows["timestamp"], np.float32), (np.arange(n) / fps).astype(np.float32)),
              "timestamps are not frame_index / fps")
        state = np.array(rows["observation.state"])
        action = np.array(rows["action"])
        check(np.allclose(action[:-1], state[1:]) and np.allclose(action[-1], state[-1]), "action is not the next state")
        check(np.allclose(np.linalg.norm(state[:, 3:7], axis=1), 1, atol=1e-5), "orientation not a unit quaternion")
        check(np.all(np.sum(state[1:, 3:7] * state[:-1, 3:7], axis=1) > 0), "quaternion sign jumps")
        task = tasks.index[rows["task_index"][0]]
        check(e["tasks"] == [task], f"episode tasks {e['tasks']} vs {task}")

        cams, dur, kfs = inspect(ingest, session, profile)
        check(sorted(f"observation.images.{c}" for c in cams) == images, f"cameras {sorted(cams)} vs {images}")
        for img in images:
            h, w, _ = feats[img]["shape"]
            check(cams[img.split(".")[-1]] == f"{w}x{h}", f"{img}: {w}x{h} vs inspect {cams[img.split('.')[-1]]}")
            for k in [0, n // 2, n - 1]:
                px = Image.open(io.BytesIO(rows[img][k]["bytes"]))
                check(px.format == "PNG" and px.size == (w, h) and px.mode == "RGB", f"{img} frame {k}: {px.format} {px.size} {px.mode}")
        # The clock spans the streams' common time, less than a frame short
        # of the recording at each end.
        check(abs(n - dur * fps) <= 2 + 0.02 * dur * fps, f"{n} frames for {dur} s at {fps} Hz")
        flagged = [k for k in range(n) if rows["keyframe.is_keyframe"][k] == 1]
        check(len(flagged) == len(kfs), f"{len(flagged)} keyframe frames, inspect has {len(kfs)}")
        nxt = np.array(rows["keyframe.next_pose"])
        phase = rows["keyframe.phase"]
        for k, (step, ph, _, tcp) in zip(flagged, kfs):
            check(PHASES[phase[k]] == ph or (ph == "place" and step < kfs[-1][0] and phase[k] == 0), f"frame {k}: phase {phase[k]} at a {ph}")
            if k > 0:
                check(np.allclose(nxt[k - 1, :3], tcp, atol=6e-5), f"frame {k - 1}: next keyframe {nxt[k - 1, :3]} vs inspect {tcp}")
        check(phase[0] == 0, "the first frame is not approaching")
        total += n
    check(total == info["total_frames"], "total_frames")
    print(f"check_lerobot: layout, schema, {total} frames of {len(eps)} episodes and their keyframes agree with mp-ingest --inspect")

    if not real:
        return
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/matchpolicy-export", root=root)
    check(len(ds) == info["total_frames"], f"LeRobotDataset has {len(ds)} frames")
    check(ds.num_episodes == len(eps), f"LeRobotDataset has {ds.num_episodes} episodes")
    check(ds.fps == fps, "fps")
    table = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0)).to_pydict()
    for i in [0, 1, eps[0]["length"] - 1]:
        item = ds[i]
        check(np.allclose(item["observation.state"].numpy(), table["observation.state"][i]), f"item {i} state")
        check(np.allclose(item["action"].numpy(), table["action"][i]), f"item {i} action")
        check(item["task"] == eps[0]["tasks"][0], f"item {i} task {item['task']!r}")
        for img in images:
            x = item[img].numpy()
            png = np.asarray(Image.open(io.BytesIO(table[img][i]["bytes"])), np.float32) / 255.0
            check(x.shape == (3,) + png.shape[:2], f"item {i} {img} shape {x.shape}")
            check(np.allclose(x.transpose(1, 2, 0), png, atol=1e-6), f"item {i} {img} pixels")
    last = ds[len(ds) - 1]
    check(int(last["episode_index"]) == len(eps) - 1, "last item's episode")
    print(f"check_lerobot: LeRobotDataset (lerobot {__import__('lerobot').__version__}) loads {len(ds)} frames, "
          f"{ds.num_episodes} episodes; items match the Parquet rows")


main()
