//! Foxglove's schemas in protobuf, for sessions recorded outside ROS
//! (`generate --foxglove`): the descriptor set every channel carries, and
//! the messages encoded through it.
//!
//! The descriptors are built here field by field, with the field numbers
//! and types of Foxglove's published `.proto` files, so no protoc is
//! needed at build time.

use std::sync::LazyLock;

use prost_reflect::prost::Message;
use prost_reflect::prost_types::field_descriptor_proto::{Label, Type};
use prost_reflect::prost_types::{
    DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet,
};
use prost_reflect::{DescriptorPool, DynamicMessage, MessageDescriptor, Value};

use crate::ros::Stamp;

fn field(name: &str, number: i32, ty: Type, type_name: Option<&str>, repeated: bool) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.into()),
        number: Some(number),
        label: Some(if repeated {
            Label::Repeated
        } else {
            Label::Optional
        } as i32),
        r#type: Some(ty as i32),
        type_name: type_name.map(Into::into),
        json_name: Some(name.into()),
        ..Default::default()
    }
}

fn message(name: &str, fields: Vec<FieldDescriptorProto>) -> DescriptorProto {
    DescriptorProto {
        name: Some(name.into()),
        field: fields,
        ..Default::default()
    }
}

/// The descriptor set: `google/protobuf/timestamp.proto` and Foxglove's
/// messages used here.
fn descriptor_set() -> FileDescriptorSet {
    use Type::*;
    let ts = Some(".google.protobuf.Timestamp");
    let timestamp = FileDescriptorProto {
        name: Some("google/protobuf/timestamp.proto".into()),
        package: Some("google.protobuf".into()),
        message_type: vec![message(
            "Timestamp",
            vec![
                field("seconds", 1, Int64, None, false),
                field("nanos", 2, Int32, None, false),
            ],
        )],
        syntax: Some("proto3".into()),
        ..Default::default()
    };
    let xyz = |n: &str, w: bool| {
        let mut f = vec![
            field("x", 1, Double, None, false),
            field("y", 2, Double, None, false),
            field("z", 3, Double, None, false),
        ];
        if w {
            f.push(field("w", 4, Double, None, false));
        }
        message(n, f)
    };
    let foxglove = FileDescriptorProto {
        name: Some("foxglove/schemas.proto".into()),
        package: Some("foxglove".into()),
        dependency: vec!["google/protobuf/timestamp.proto".into()],
        message_type: vec![
            xyz("Vector3", false),
            xyz("Quaternion", true),
            message(
                "RawImage",
                vec![
                    field("timestamp", 1, Message, ts, false),
                    field("frame_id", 7, String, None, false),
                    field("width", 2, Fixed32, None, false),
                    field("height", 3, Fixed32, None, false),
                    field("encoding", 4, String, None, false),
                    field("step", 5, Fixed32, None, false),
                    field("data", 6, Bytes, None, false),
                ],
            ),
            message(
                "CompressedImage",
                vec![
                    field("timestamp", 1, Message, ts, false),
                    field("frame_id", 4, String, None, false),
                    field("data", 2, Bytes, None, false),
                    field("format", 3, String, None, false),
                ],
            ),
            message(
                "CameraCalibration",
                vec![
                    field("timestamp", 1, Message, ts, false),
                    field("frame_id", 9, String, None, false),
                    field("width", 2, Fixed32, None, false),
                    field("height", 3, Fixed32, None, false),
                    field("distortion_model", 4, String, None, false),
                    field("D", 5, Double, None, true),
                    field("K", 6, Double, None, true),
                    field("R", 7, Double, None, true),
                    field("P", 8, Double, None, true),
                ],
            ),
            message(
                "FrameTransform",
                vec![
                    field("timestamp", 1, Message, ts, false),
                    field("parent_frame_id", 2, String, None, false),
                    field("child_frame_id", 3, String, None, false),
                    field("translation", 4, Message, Some(".foxglove.Vector3"), false),
                    field("rotation", 5, Message, Some(".foxglove.Quaternion"), false),
                ],
            ),
            message(
                "FrameTransforms",
                vec![field(
                    "transforms",
                    1,
                    Message,
                    Some(".foxglove.FrameTransform"),
                    true,
                )],
            ),
        ],
        syntax: Some("proto3".into()),
        ..Default::default()
    };
    FileDescriptorSet {
        file: vec![timestamp, foxglove],
    }
}

struct Schemas {
    bytes: Vec<u8>,
    pool: DescriptorPool,
}

static SCHEMAS: LazyLock<Schemas> = LazyLock::new(|| {
    let set = descriptor_set();
    let bytes = set.encode_to_vec();
    let pool = DescriptorPool::decode(bytes.as_slice()).expect("the built-in descriptor set is valid");
    Schemas { bytes, pool }
});

/// The descriptor set each Foxglove channel's schema carries.
pub fn schema_data() -> &'static [u8] {
    &SCHEMAS.bytes
}

fn descriptor(name: &str) -> MessageDescriptor {
    SCHEMAS
        .pool
        .get_message_by_name(name)
        .expect("built-in descriptors define every message written")
}

fn build(name: &str, fields: Vec<(&str, Value)>) -> DynamicMessage {
    let mut m = DynamicMessage::new(descriptor(name));
    for (k, v) in fields {
        m.set_field_by_name(k, v);
    }
    m
}

fn timestamp(stamp: Stamp) -> Value {
    Value::Message(build(
        "google.protobuf.Timestamp",
        vec![
            ("seconds", Value::I64((stamp.0 / 1_000_000_000) as i64)),
            ("nanos", Value::I32((stamp.0 % 1_000_000_000) as i32)),
        ],
    ))
}

/// `foxglove.RawImage`.
pub fn raw_image(
    stamp: Stamp,
    frame_id: &str,
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    data: &[u8],
) -> Vec<u8> {
    build(
        "foxglove.RawImage",
        vec![
            ("timestamp", timestamp(stamp)),
            ("frame_id", Value::String(frame_id.into())),
            ("width", Value::U32(width)),
            ("height", Value::U32(height)),
            ("encoding", Value::String(encoding.into())),
            ("step", Value::U32(step)),
            ("data", Value::Bytes(data.to_vec().into())),
        ],
    )
    .encode_to_vec()
}

/// `foxglove.CompressedImage`.
pub fn compressed_image(stamp: Stamp, frame_id: &str, format: &str, data: &[u8]) -> Vec<u8> {
    build(
        "foxglove.CompressedImage",
        vec![
            ("timestamp", timestamp(stamp)),
            ("frame_id", Value::String(frame_id.into())),
            ("format", Value::String(format.into())),
            ("data", Value::Bytes(data.to_vec().into())),
        ],
    )
    .encode_to_vec()
}

/// `foxglove.CameraCalibration` of an undistorted pinhole camera.
pub fn calibration(stamp: Stamp, frame_id: &str, width: u32, height: u32, k: &[f64; 9]) -> Vec<u8> {
    let list = |v: &[f64]| Value::List(v.iter().map(|x| Value::F64(*x)).collect());
    let p = [
        k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
    ];
    build(
        "foxglove.CameraCalibration",
        vec![
            ("timestamp", timestamp(stamp)),
            ("frame_id", Value::String(frame_id.into())),
            ("width", Value::U32(width)),
            ("height", Value::U32(height)),
            ("distortion_model", Value::String("plumb_bob".into())),
            ("D", list(&[0.0; 5])),
            ("K", list(k)),
            ("R", list(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])),
            ("P", list(&p)),
        ],
    )
    .encode_to_vec()
}

/// `foxglove.FrameTransforms`: (parent, child, translation, rotation xyzw).
pub fn frame_transforms(stamp: Stamp, items: &[(String, String, [f64; 3], [f64; 4])]) -> Vec<u8> {
    let transforms = items
        .iter()
        .map(|(p, c, t, r)| {
            Value::Message(build(
                "foxglove.FrameTransform",
                vec![
                    ("timestamp", timestamp(stamp)),
                    ("parent_frame_id", Value::String(p.clone())),
                    ("child_frame_id", Value::String(c.clone())),
                    (
                        "translation",
                        Value::Message(build(
                            "foxglove.Vector3",
                            vec![
                                ("x", Value::F64(t[0])),
                                ("y", Value::F64(t[1])),
                                ("z", Value::F64(t[2])),
                            ],
                        )),
                    ),
                    (
                        "rotation",
                        Value::Message(build(
                            "foxglove.Quaternion",
                            vec![
                                ("x", Value::F64(r[0])),
                                ("y", Value::F64(r[1])),
                                ("z", Value::F64(r[2])),
                                ("w", Value::F64(r[3])),
                            ],
                        )),
                    ),
                ],
            ))
        })
        .collect();
    build(
        "foxglove.FrameTransforms",
        vec![("transforms", Value::List(transforms))],
    )
    .encode_to_vec()
}

/// The gripper opening as JSON (Foxglove has no joint-state schema): the
/// profile names this topic and its `opening` field.
pub fn gripper_json(stamp: Stamp, opening: f64) -> Vec<u8> {
    serde_json::json!({
        "timestamp": {"sec": stamp.0 / 1_000_000_000, "nsec": stamp.0 % 1_000_000_000},
        "opening": opening,
    })
    .to_string()
    .into_bytes()
}

/// The JSON schema of [`gripper_json`]'s messages.
pub const GRIPPER_JSON_SCHEMA: &str = r#"{"type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"opening":{"type":"number","description":"total finger opening, metres"}}}"#;
