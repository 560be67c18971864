"""Re-encodes a raw ROS 2 recording as another writer would record it,
with the official Python packages, so that mp-ingest is tested against
their encoders rather than only its own:

  ros2-compressed  image_transport's topics through mcap-ros2-support:
                   colour as jpeg (Pillow, quality 90) on
                   <cam>/color/image_raw/compressed, masks as png on
                   <cam>/mask/compressed, 16UC1 depth as compressedDepth
                   (12-byte config header + 16-bit png) on
                   <cam>/aligned_depth_to_color/image_raw/compressedDepth.
  foxglove         Foxglove's protobuf schemas through mcap-protobuf-support
                   and foxglove-schemas-protobuf: RawImage, CameraCalibration,
                   FrameTransforms, and JointStates for the gripper (named in
                   the profile written beside OUT); labels, task and
                   keyframes are copied as ROS 2 messages.

usage: reencode_with_python.py {ros2-compressed,foxglove} IN.mcap OUT.mcap
"""

import io
import struct
import sys

import numpy as np
from PIL import Image
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

COMPRESSED_IMAGE = """std_msgs/Header header
string format
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def pixels(msg):
    """A raw sensor_msgs/Image as a numpy array (rows, cols[, channels])."""
    kinds = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "mono8": (np.uint8, 1),
             "16UC1": ("<u2", 1), "mono16": ("<u2", 1)}
    dtype, ch = kinds[msg.encoding]
    a = np.frombuffer(bytes(msg.data), dtype=dtype)
    per_row = msg.step // np.dtype(dtype).itemsize
    a = a.reshape(msg.height, per_row)[:, : msg.width * ch]
    return a.reshape(msg.height, msg.width, ch) if ch > 1 else a.reshape(msg.height, msg.width)


def encode(img, fmt, **kw):
    out = io.BytesIO()
    img.save(out, format=fmt, **kw)
    return out.getvalue()


def ros2_compressed(src, dst):
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        writer = Ros2Writer(out, compression=CompressionType.ZSTD)
        schemas = {}

        def schema(name, text):
            if name not in schemas:
                schemas[name] = writer.register_msgdef(name, text)
            return schemas[name]

        n = 0
        for sch, channel, message, m in reader.iter_decoded_messages():
            topic, name, body = channel.topic, sch.name, m
            if sch.name == "sensor_msgs/msg/Image":
                a = pixels(m)
                header = {"stamp": {"sec": m.header.stamp.sec, "nanosec": m.header.stamp.nanosec},
                          "frame_id": m.header.frame_id}
                if topic.endswith("/mask"):
                    fmt, data, topic = f"{m.encoding}; png compressed {m.encoding}", encode(Image.fromarray(a), "PNG"), topic + "/compressed"
                elif m.encoding in ("16UC1", "mono16"):
                    head = struct.pack("<iff", 0, 0.0, 0.0)
                    png = encode(Image.fromarray(a.astype(np.uint16)), "PNG")
                    fmt, data, topic = "16UC1; compressedDepth png", head + png, topic + "/compressedDepth"
                else:
                    rgb = a[:, :, ::-1] if m.encoding == "bgr8" else a
                    fmt, data = f"{m.encoding}; jpeg compressed bgr8", encode(Image.fromarray(np.ascontiguousarray(rgb)), "JPEG", quality=90)
                    topic = topic + "/compressed"
                name, body = "sensor_msgs/msg/CompressedImage", {"header": header, "format": fmt, "data": data}
                text = COMPRESSED_IMAGE
            else:
                text = sch.data.decode()
            writer.write_message(topic, schema(name, text), body,
                                 log_time=message.log_time, publish_time=message.publish_time)
            n += 1
        writer.finish()
    print(f"{dst}: {n} messages, images as image_transport's compressed topics (mcap-ros2-support)")


def foxglove(src, dst):
    from google.protobuf.timestamp_pb2 import Timestamp
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.JointState_pb2 import JointState
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from mcap_protobuf.schema import register_schema

    def stamp(h):
        return Timestamp(seconds=h.stamp.sec, nanos=h.stamp.nanosec)

    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        w = McapWriter(out, compression=CompressionType.ZSTD)
        w.start(library="reencode_with_python (mcap-protobuf-support)")
        schemas, channels = {}, {}

        def channel(topic, key, register, encoding):
            if topic not in channels:
                if key not in schemas:
                    schemas[key] = register()
                channels[topic] = w.register_channel(topic=topic, message_encoding=encoding, schema_id=schemas[key])
            return channels[topic]

        def proto(topic, msg):
            cls = type(msg)
            return channel(topic, cls.DESCRIPTOR.full_name, lambda: register_schema(w, cls), "protobuf"), msg.SerializeToString()

        n = 0
        for sch, ch, message, m in reader.iter_decoded_messages():
            name = sch.name
            if name == "sensor_msgs/msg/Image":
                cid, data = proto(ch.topic, RawImage(timestamp=stamp(m.header), frame_id=m.header.frame_id,
                                                     width=m.width, height=m.height, encoding=m.encoding,
                                                     step=m.step, data=bytes(m.data)))
            elif name == "sensor_msgs/msg/CameraInfo":
                cid, data = proto(ch.topic, CameraCalibration(timestamp=stamp(m.header), frame_id=m.header.frame_id,
                                                              width=m.width, height=m.height,
                                                              distortion_model=m.distortion_model,
                                                              D=list(m.d), K=list(m.k), R=list(m.r), P=list(m.p)))
            elif name == "tf2_msgs/msg/TFMessage":
                ts = [FrameTransform(timestamp=stamp(t.header), parent_frame_id=t.header.frame_id,
                                     child_frame_id=t.child_frame_id,
                                     translation=Vector3(x=t.transform.translation.x, y=t.transform.translation.y,
                                                         z=t.transform.translation.z),
                                     rotation=Quaternion(x=t.transform.rotation.x, y=t.transform.rotation.y,
                                                         z=t.transform.rotation.z, w=t.transform.rotation.w))
                      for t in m.transforms]
                cid, data = proto(ch.topic, FrameTransforms(transforms=ts))
            elif name == "sensor_msgs/msg/JointState":
                joints = [JointState(name=j, position=p) for j, p in zip(m.name, m.position)]
                cid, data = proto(ch.topic, JointStates(timestamp=stamp(m.header), joints=joints))
            else:
                # Labels, task, keyframes: copied as recorded (ROS 2 CDR).
                cid = channel(ch.topic, name, lambda: w.register_schema(name=name, encoding=sch.encoding, data=sch.data), "cdr")
                data = message.data
            w.add_message(channel_id=cid, log_time=message.log_time, publish_time=message.publish_time,
                          data=data, sequence=n)
            n += 1
        w.finish()
    profile = dst.rsplit(".mcap", 1)[0] + ".profile.toml"
    with open(profile, "w") as p:
        p.write('gripper_topic = "/joint_states"\ngripper_field = "joints.position"\n')
    print(f"{dst}: {n} messages with Foxglove protobuf schemas (mcap-protobuf-support); profile {profile}")


if __name__ == "__main__":
    mode, src, dst = sys.argv[1:4]
    {"ros2-compressed": ros2_compressed, "foxglove": foxglove}[mode](src, dst)
