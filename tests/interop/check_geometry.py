"""Check a noise-free recording's geometry from the recorded messages
alone: deproject each camera's table pixels (mask id 0, valid depth) with
CameraInfo.k and the /tf_static camera pose, and require them to lie on the
table plane z = 0 (mean |z| < 1 mm). This catches any disagreement between
K, the optical-frame convention, the TF direction and the depth units.

usage: python check_geometry.py RECORDING.mcap
"""
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def quat_to_matrix(q):
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def main(path):
    statics, infos, depths, masks = {}, {}, {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _, m in reader.iter_decoded_messages():
            if channel.topic == "/tf_static":
                for t in m.transforms:
                    statics[t.child_frame_id] = t.transform
            elif schema.name == "sensor_msgs/msg/CameraInfo":
                infos.setdefault(m.header.frame_id, m)
            elif schema.name == "sensor_msgs/msg/Image" and "depth" in channel.topic:
                depths.setdefault(m.header.frame_id, m)
            elif schema.name == "sensor_msgs/msg/Image" and channel.topic.endswith("mask"):
                masks.setdefault(m.header.frame_id, m)
    ok = True
    for frame, info in infos.items():
        d, mk, tf = depths[frame], masks[frame], statics[frame]
        assert d.encoding == "32FC1", "run on a --depth 32FC1 --no-noise recording"
        depth = np.frombuffer(bytes(d.data), dtype="<f4").reshape(d.height, d.width)
        mdt = np.uint8 if mk.encoding == "mono8" else "<u2"
        mask = np.frombuffer(bytes(mk.data), dtype=mdt).reshape(mk.height, mk.width)
        k = np.array(info.k).reshape(3, 3)
        v, u = np.nonzero((mask == 0) & np.isfinite(depth) & (depth > 0))
        z = depth[v, u]
        pc = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], 1)
        r = quat_to_matrix(tf.rotation)
        t = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        pw = pc @ r.T + t
        on_table = (np.abs(pw[:, 0]) < 0.45) & (np.abs(pw[:, 1]) < 0.45)
        err = float(np.mean(np.abs(pw[on_table, 2])))
        print(f"{frame}: {on_table.sum()} table pixels, mean |z| = {err * 1e3:.3f} mm")
        ok &= on_table.sum() > 1000 and err < 0.001
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main(sys.argv[1])
