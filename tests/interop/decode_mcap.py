"""Decode every message of matchpolicy-generated recordings with the
official readers: `mcap` + `mcap-ros2-support` for MCAP files, `rosbags`
for rosbag2 directories. Exits non-zero on any failure.

usage: python decode_mcap.py PATH [PATH ...]   (MCAP files or rosbag2 dirs)
"""
import sys
from pathlib import Path

EXPECTED = {
    "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "sensor_msgs/msg/JointState",
    "tf2_msgs/msg/TFMessage", "vision_msgs/msg/LabelInfo", "std_msgs/msg/String",
}


def check_image(m, topic):
    n = m.step * m.height
    assert len(m.data) == n, f"{topic}: {len(m.data)} bytes, step*height = {n}"
    assert m.encoding in ("rgb8", "bgr8", "16UC1", "32FC1", "mono8", "mono16"), m.encoding


def decode_mcap(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    counts, types = {}, set()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, ros in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            types.add(schema.name)
            if schema.name == "sensor_msgs/msg/Image":
                check_image(ros, channel.topic)
            if schema.name == "tf2_msgs/msg/TFMessage":
                for t in ros.transforms:
                    q = t.transform.rotation
                    assert abs(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w - 1) < 1e-6
    return counts, types


def decode_rosbag2(path):
    from rosbags.highlevel import AnyReader
    counts, types = {}, set()
    with AnyReader([Path(path)]) as reader:
        for conn, _, raw in reader.messages():
            m = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            types.add(conn.msgtype)
            if conn.msgtype == "sensor_msgs/msg/Image":
                check_image(m, conn.topic)
    return counts, types


def main():
    ok = True
    for p in sys.argv[1:]:
        path = Path(p)
        counts, types = decode_rosbag2(path) if path.is_dir() else decode_mcap(path)
        missing = {"sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage",
                   "sensor_msgs/msg/JointState", "vision_msgs/msg/LabelInfo"} - types
        unexpected = types - EXPECTED
        total = sum(counts.values())
        print(f"{path.name}: {total} messages on {len(counts)} topics decoded")
        if missing or unexpected or total == 0:
            print(f"  missing types {sorted(missing)}, unexpected {sorted(unexpected)}")
            ok = False
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
