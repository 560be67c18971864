//! MCAP recorded outside ROS, with Foxglove's schemas: `foxglove.RawImage`,
//! `foxglove.CompressedImage`, `foxglove.CameraCalibration`,
//! `foxglove.FrameTransform(s)`, in protobuf (decoded from the descriptor
//! set the file carries for each schema) or JSON.
//!
//! Both encodings are read into one small tree ([`Node`]), so that each
//! message type is read once, by field name, whatever the encoding: the
//! protobuf field numbers of a writer's schema are not assumed.

use std::borrow::Cow;
use std::collections::BTreeMap;

use base64::Engine;
use prost_reflect::{DescriptorPool, DynamicMessage, MessageDescriptor, ReflectMessage, Value};

use crate::images::{Encoded, ImageMsg, Raw};
use crate::messages::{CameraInfo, Nanos, TransformStamped};

/// A decoded message: numbers, strings, bytes, lists and named fields.
#[derive(Clone, Debug, PartialEq)]
pub enum Node {
    Num(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Node>),
    Map(BTreeMap<String, Node>),
    Null,
}

impl Node {
    fn field(&self, name: &str) -> Option<&Node> {
        match self {
            Node::Map(m) => m.get(name),
            _ => None,
        }
    }

    /// The node at a dotted path ("position.gripper"). Through a list,
    /// the path goes on in every element ("joints.position" of
    /// `foxglove.JointStates` is the list of every joint's position).
    pub fn path(&self, path: &str) -> Option<Node> {
        let mut node = self.clone();
        for k in path.split('.') {
            node = match node {
                Node::List(l) => Node::List(l.iter().filter_map(|n| n.field(k).cloned()).collect()),
                n => n.field(k)?.clone(),
            };
        }
        Some(node)
    }

    fn num(&self, name: &str) -> Result<f64, String> {
        match self.field(name) {
            Some(Node::Num(x)) => Ok(*x),
            Some(Node::Null) | None => Err(format!("field '{name}' is missing")),
            Some(_) => Err(format!("field '{name}' is not a number")),
        }
    }

    /// A number field, 0 when absent (protobuf leaves zeros out of JSON
    /// writers' output too).
    fn num_or_zero(&self, name: &str) -> Result<f64, String> {
        match self.field(name) {
            None | Some(Node::Null) => Ok(0.0),
            _ => self.num(name),
        }
    }

    fn string(&self, name: &str) -> String {
        match self.field(name) {
            Some(Node::Str(s)) => s.clone(),
            _ => String::new(),
        }
    }

    /// Bytes: protobuf `bytes`, or base64 text in JSON.
    fn bytes(&self, name: &str) -> Result<Vec<u8>, String> {
        match self.field(name) {
            Some(Node::Bytes(b)) => Ok(b.clone()),
            Some(Node::Str(s)) => base64::engine::general_purpose::STANDARD
                .decode(s)
                .map_err(|e| format!("field '{name}' is not base64 ({e})")),
            Some(Node::Null) | None => Ok(Vec::new()),
            Some(_) => Err(format!("field '{name}' is not bytes")),
        }
    }

    fn numbers(&self, name: &str) -> Result<Vec<f64>, String> {
        match self.field(name) {
            Some(Node::List(l)) => l
                .iter()
                .map(|n| match n {
                    Node::Num(x) => Ok(*x),
                    _ => Err(format!("field '{name}' holds a non-number")),
                })
                .collect(),
            None | Some(Node::Null) => Ok(Vec::new()),
            Some(_) => Err(format!("field '{name}' is not a list")),
        }
    }

    /// A `google.protobuf.Timestamp` (seconds, nanos) or Foxglove JSON's
    /// (sec, nsec), as nanoseconds; `None` when absent or zero.
    pub fn stamp(&self) -> Option<Nanos> {
        let t = self.field("timestamp")?;
        let get = |a: &str, b: &str| {
            t.num_or_zero(a)
                .ok()
                .filter(|x| *x != 0.0)
                .or_else(|| t.num_or_zero(b).ok())
                .unwrap_or(0.0)
        };
        let (s, n) = (get("seconds", "sec"), get("nanos", "nsec"));
        let ns = s.max(0.0) * 1e9 + n.max(0.0);
        (ns > 0.0 && ns.is_finite()).then_some(ns as Nanos)
    }

    fn vector(&self, name: &str, keys: &[&str]) -> Result<Vec<f64>, String> {
        let v = self
            .field(name)
            .ok_or_else(|| format!("field '{name}' is missing"))?;
        keys.iter()
            .map(|k| v.num_or_zero(k).map_err(|e| format!("{name}: {e}")))
            .collect()
    }
}

fn from_value(v: &Value) -> Node {
    match v {
        Value::Bool(b) => Node::Num(if *b { 1.0 } else { 0.0 }),
        Value::I32(x) => Node::Num(*x as f64),
        Value::I64(x) => Node::Num(*x as f64),
        Value::U32(x) => Node::Num(*x as f64),
        Value::U64(x) => Node::Num(*x as f64),
        Value::F32(x) => Node::Num(*x as f64),
        Value::F64(x) => Node::Num(*x),
        Value::EnumNumber(x) => Node::Num(*x as f64),
        Value::String(s) => Node::Str(s.clone()),
        Value::Bytes(b) => Node::Bytes(b.to_vec()),
        Value::Message(m) => from_message(m),
        Value::List(l) => Node::List(l.iter().map(from_value).collect()),
        Value::Map(_) => Node::Null,
    }
}

fn from_message(m: &DynamicMessage) -> Node {
    let mut out = BTreeMap::new();
    for f in m.descriptor().fields() {
        out.insert(f.name().to_owned(), from_value(&m.get_field(&f)));
    }
    Node::Map(out)
}

fn from_json(v: &serde_json::Value) -> Node {
    match v {
        serde_json::Value::Null => Node::Null,
        serde_json::Value::Bool(b) => Node::Num(if *b { 1.0 } else { 0.0 }),
        serde_json::Value::Number(n) => n.as_f64().map_or(Node::Null, Node::Num),
        serde_json::Value::String(s) => Node::Str(s.clone()),
        serde_json::Value::Array(a) => Node::List(a.iter().map(from_json).collect()),
        serde_json::Value::Object(o) => Node::Map(o.iter().map(|(k, v)| (k.clone(), from_json(v))).collect()),
    }
}

/// Protobuf descriptors by schema name, decoded once per recording.
#[derive(Default)]
pub struct Decoder {
    descriptors: BTreeMap<String, Result<MessageDescriptor, String>>,
}

impl Decoder {
    /// Reads one message of schema `schema` (its descriptor set in
    /// `schema_data` for protobuf) in `encoding`.
    pub fn decode(
        &mut self,
        schema: &str,
        encoding: &str,
        schema_data: &[u8],
        payload: &[u8],
    ) -> Result<Node, String> {
        match encoding {
            "json" => {
                let v: serde_json::Value =
                    serde_json::from_slice(payload).map_err(|e| format!("not JSON ({e})"))?;
                Ok(from_json(&v))
            }
            "protobuf" => {
                let desc = self
                    .descriptors
                    .entry(schema.to_owned())
                    .or_insert_with(|| {
                        // prost-reflect panics on some damaged descriptor
                        // sets (fuzzing found an index out of bounds in its
                        // name checks): contained, it is this schema's error.
                        let pool = std::panic::catch_unwind(|| DescriptorPool::decode(schema_data))
                            .map_err(|_| format!("schema '{schema}' is a damaged protobuf descriptor set"))?
                            .map_err(|e| {
                                format!("schema '{schema}' is not a protobuf descriptor set ({e})")
                            })?;
                        pool.get_message_by_name(schema)
                            .ok_or_else(|| format!("the descriptor set of '{schema}' does not define it"))
                    })
                    .clone()?;
                let m = DynamicMessage::decode(desc, payload)
                    .map_err(|e| format!("protobuf does not decode ({e})"))?;
                Ok(from_message(&m))
            }
            e => Err(format!("message encoding '{e}' is not protobuf or json")),
        }
    }
}

/// Whether a schema is one of the Foxglove types read here.
pub fn is_foxglove(schema: &str) -> bool {
    matches!(
        schema,
        "foxglove.RawImage"
            | "foxglove.CompressedImage"
            | "foxglove.CameraCalibration"
            | "foxglove.FrameTransform"
            | "foxglove.FrameTransforms"
    )
}

/// A `foxglove.RawImage` or `foxglove.CompressedImage`.
pub fn image(
    schema: &str,
    encoding: &str,
    schema_data: &[u8],
    payload: &[u8],
) -> Result<ImageMsg<'static>, String> {
    let n = Decoder::default().decode(schema, encoding, schema_data, payload)?;
    let stamp = n.stamp().unwrap_or(0);
    let frame_id = n.string("frame_id");
    let data = Cow::Owned(n.bytes("data")?);
    let dim = |k: &str| -> Result<u32, String> {
        let x = n.num(k)?;
        if x >= 0.0 && x <= u32::MAX as f64 && x.fract() == 0.0 {
            Ok(x as u32)
        } else {
            Err(format!("field '{k}' = {x} is not a size"))
        }
    };
    let body = match schema {
        "foxglove.RawImage" => Encoded::Raw(Raw {
            width: dim("width")?,
            height: dim("height")?,
            encoding: n.string("encoding"),
            big_endian: false,
            step: dim("step")?,
            data,
        }),
        "foxglove.CompressedImage" => Encoded::Compressed {
            format: n.string("format"),
            data,
        },
        s => return Err(format!("'{s}' is not a Foxglove image schema")),
    };
    Ok(ImageMsg {
        stamp,
        frame_id,
        body,
    })
}

/// A `foxglove.CameraCalibration` as the contract's intrinsics.
pub fn calibration(n: &Node, log_time: Nanos) -> Result<CameraInfo, String> {
    let k = n.numbers("K")?;
    let k: [f64; 9] = k
        .try_into()
        .map_err(|k: Vec<f64>| format!("K has {} entries, not 9", k.len()))?;
    let size = |f: &str| -> Result<u32, String> {
        let x = n.num_or_zero(f)?;
        (x >= 0.0 && x <= u32::MAX as f64)
            .then_some(x as u32)
            .ok_or(format!("{f} = {x}"))
    };
    Ok(CameraInfo {
        stamp: n.stamp().unwrap_or(log_time),
        frame_id: n.string("frame_id"),
        height: size("height")?,
        width: size("width")?,
        k,
    })
}

fn transform(n: &Node, log_time: Nanos) -> Result<TransformStamped, String> {
    let t = n.vector("translation", &["x", "y", "z"])?;
    let r = n.vector("rotation", &["x", "y", "z", "w"])?;
    Ok(TransformStamped {
        stamp: n.stamp().unwrap_or(log_time),
        parent: n.string("parent_frame_id"),
        child: n.string("child_frame_id"),
        translation: [t[0], t[1], t[2]],
        rotation: [r[0], r[1], r[2], r[3]],
    })
}

/// A `foxglove.FrameTransform` or `foxglove.FrameTransforms`.
pub fn transforms(schema: &str, n: &Node, log_time: Nanos) -> Result<Vec<TransformStamped>, String> {
    match schema {
        "foxglove.FrameTransform" => Ok(vec![transform(n, log_time)?]),
        _ => match n.field("transforms") {
            Some(Node::List(l)) => l.iter().map(|t| transform(t, log_time)).collect(),
            None | Some(Node::Null) => Ok(Vec::new()),
            Some(_) => Err("field 'transforms' is not a list".into()),
        },
    }
}

/// The number at `field` (a dotted path) of any decoded message: the
/// gripper opening, which Foxglove has no schema for.
pub fn number_at(n: &Node, field: &str) -> Result<f64, String> {
    match n.path(field).as_ref() {
        Some(Node::Num(x)) if x.is_finite() => Ok(*x),
        Some(Node::Num(x)) => Err(format!("field '{field}' is {x}")),
        Some(Node::List(l)) if !l.is_empty() => {
            // A list of finger positions: their sum, as for joint states.
            l.iter()
                .map(|v| match v {
                    Node::Num(x) if x.is_finite() => Ok(*x),
                    _ => Err(format!("field '{field}' holds a non-number")),
                })
                .sum()
        }
        Some(_) => Err(format!("field '{field}' is not a number")),
        None => Err(format!("field '{field}' is missing")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json(v: serde_json::Value) -> Node {
        Decoder::default()
            .decode("", "json", &[], v.to_string().as_bytes())
            .expect("json")
    }

    #[test]
    fn json_messages_read_like_protobuf_ones() {
        let n = json(serde_json::json!({
            "transforms": [{
                "timestamp": {"sec": 2, "nsec": 500},
                "parent_frame_id": "world", "child_frame_id": "tcp",
                "translation": {"x": 0.1, "y": 0.2, "z": 0.3},
                "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
            }]
        }));
        let t = transforms("foxglove.FrameTransforms", &n, 7).expect("transforms");
        assert_eq!(t.len(), 1);
        assert_eq!(
            (t[0].stamp, t[0].parent.as_str(), t[0].child.as_str()),
            (2_000_000_500, "world", "tcp")
        );
        assert_eq!(t[0].translation, [0.1, 0.2, 0.3]);
        assert_eq!(t[0].rotation, [0.0, 0.0, 0.0, 1.0]);

        // Bytes are base64 in Foxglove's JSON.
        let pixels = [1u8, 2, 3, 4];
        let img = serde_json::json!({
            "timestamp": {"sec": 1, "nsec": 0}, "frame_id": "cam", "width": 2, "height": 1,
            "encoding": "mono16", "step": 4,
            "data": base64::engine::general_purpose::STANDARD.encode(pixels)
        });
        let m = image("foxglove.RawImage", "json", &[], img.to_string().as_bytes()).expect("image");
        let Encoded::Raw(Raw {
            width, step, data, ..
        }) = &m.body
        else {
            panic!("raw")
        };
        assert_eq!((*width, *step, &data[..]), (2, 4, &pixels[..]));
        assert_eq!(m.stamp, 1_000_000_000);

        let c = calibration(
            &json(serde_json::json!({"width": 4, "height": 3, "K": [1, 0, 2, 0, 1, 1, 0, 0, 1]})),
            9,
        )
        .expect("calibration");
        assert_eq!((c.width, c.height, c.k[2], c.stamp), (4, 3, 2.0, 9));
        assert!(
            calibration(&json(serde_json::json!({"K": [1, 2]})), 0)
                .unwrap_err()
                .contains("K has 2")
        );
    }

    #[test]
    fn the_gripper_field_is_found_by_path_and_bad_input_is_named() {
        let n = json(serde_json::json!({
            "hand": {"fingers": [0.01, 0.015]}, "opening": 0.04,
            "joints": [{"name": "left", "position": 0.02}, {"name": "right", "position": 0.03}]
        }));
        assert_eq!(number_at(&n, "opening"), Ok(0.04));
        assert!((number_at(&n, "hand.fingers").expect("sum") - 0.025).abs() < 1e-12);
        assert!((number_at(&n, "joints.position").expect("sum") - 0.05).abs() < 1e-12);
        assert!(number_at(&n, "hand.palm").unwrap_err().contains("missing"));
        let e = Decoder::default().decode("x", "msgpack", &[], b"").unwrap_err();
        assert!(e.contains("'msgpack'"), "{e}");
        let e = Decoder::default()
            .decode("foxglove.RawImage", "protobuf", b"\xff\xff", b"")
            .unwrap_err();
        assert!(e.contains("descriptor set"), "{e}");
    }
}
