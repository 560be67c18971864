//! ROS 2 messages as they travel in a `ros2 bag record` MCAP: CDR
//! (little-endian, XCDR1) payloads and `ros2msg` schemas with their
//! dependency sections, so any ROS 2 or MCAP tool decodes what we write.

/// A CDR serialiser. Alignment is relative to the start of the payload,
/// after the 4-byte encapsulation header, as the standard requires.
pub struct Cdr {
    buf: Vec<u8>,
}

impl Default for Cdr {
    fn default() -> Self {
        Self::new()
    }
}

impl Cdr {
    pub fn new() -> Self {
        // CDR_LE representation identifier, no options.
        Self {
            buf: vec![0x00, 0x01, 0x00, 0x00],
        }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.extend(std::iter::repeat_n(0u8, pad));
    }

    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    pub fn u16(&mut self, v: u16) -> &mut Self {
        self.align(2);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn f32(&mut self, v: f32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        self
    }

    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
        self
    }

    pub fn f64_seq(&mut self, v: &[f64]) -> &mut Self {
        self.u32(v.len() as u32);
        for x in v {
            self.f64(*x);
        }
        self
    }

    pub fn f64_array(&mut self, v: &[f64]) -> &mut Self {
        for x in v {
            self.f64(*x);
        }
        self
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// A stamp in nanoseconds since the epoch of the recording.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Stamp(pub u64);

impl Stamp {
    pub fn from_secs(s: f64) -> Self {
        Self((s * 1e9).round() as u64)
    }
    pub fn secs(self) -> f64 {
        self.0 as f64 * 1e-9
    }
}

fn header(c: &mut Cdr, stamp: Stamp, frame_id: &str) {
    c.i32((stamp.0 / 1_000_000_000) as i32)
        .u32((stamp.0 % 1_000_000_000) as u32)
        .string(frame_id);
}

/// `sensor_msgs/msg/Image`.
pub fn image(
    stamp: Stamp,
    frame_id: &str,
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    data: &[u8],
) -> Vec<u8> {
    let mut c = Cdr::new();
    header(&mut c, stamp, frame_id);
    c.u32(height)
        .u32(width)
        .string(encoding)
        .u8(0)
        .u32(step)
        .bytes(data);
    c.finish()
}

/// `sensor_msgs/msg/CompressedImage`.
pub fn compressed_image(stamp: Stamp, frame_id: &str, format: &str, data: &[u8]) -> Vec<u8> {
    let mut c = Cdr::new();
    header(&mut c, stamp, frame_id);
    c.string(format).bytes(data);
    c.finish()
}

/// `sensor_msgs/msg/CameraInfo` of an undistorted pinhole camera.
pub fn camera_info(stamp: Stamp, frame_id: &str, width: u32, height: u32, k: &[f64; 9]) -> Vec<u8> {
    let mut c = Cdr::new();
    header(&mut c, stamp, frame_id);
    c.u32(height)
        .u32(width)
        .string("plumb_bob")
        .f64_seq(&[0.0; 5])
        .f64_array(k);
    c.f64_array(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    c.f64_array(&[
        k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
    ]);
    c.u32(0).u32(0); // binning
    c.u32(0).u32(0).u32(0).u32(0).u8(0); // roi
    c.finish()
}

/// `sensor_msgs/msg/JointState` with positions only.
pub fn joint_state(stamp: Stamp, names: &[&str], positions: &[f64]) -> Vec<u8> {
    let mut c = Cdr::new();
    header(&mut c, stamp, "");
    c.u32(names.len() as u32);
    for n in names {
        c.string(n);
    }
    c.f64_seq(positions).f64_seq(&[]).f64_seq(&[]);
    c.finish()
}

/// One `geometry_msgs/msg/TransformStamped`.
pub struct Transform<'a> {
    pub parent: &'a str,
    pub child: &'a str,
    pub translation: [f64; 3],
    /// x, y, z, w.
    pub rotation: [f64; 4],
}

/// `tf2_msgs/msg/TFMessage`.
pub fn tf_message(stamp: Stamp, transforms: &[Transform<'_>]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.u32(transforms.len() as u32);
    for t in transforms {
        header(&mut c, stamp, t.parent);
        c.string(t.child);
        for v in t.translation {
            c.f64(v);
        }
        for v in t.rotation {
            c.f64(v);
        }
    }
    c.finish()
}

/// `vision_msgs/msg/LabelInfo`.
pub fn label_info(stamp: Stamp, classes: &[(u16, &str)]) -> Vec<u8> {
    let mut c = Cdr::new();
    header(&mut c, stamp, "");
    c.u32(classes.len() as u32);
    for (id, name) in classes {
        c.u16(*id).string(name);
    }
    c.f32(0.0);
    c.finish()
}

/// `std_msgs/msg/String`.
pub fn string(data: &str) -> Vec<u8> {
    let mut c = Cdr::new();
    c.string(data);
    c.finish()
}

const SEP: &str = "================================================================================\n";

const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";

/// The `ros2msg` schema text of a message type, dependencies included.
pub fn schema(type_name: &str) -> Option<String> {
    let deps = |main: &str, deps: &[&str]| {
        let mut s = main.to_owned();
        for d in deps {
            s.push_str(SEP);
            s.push_str(d);
        }
        s
    };
    Some(match type_name {
        "sensor_msgs/msg/Image" => deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
            &[HEADER, TIME],
        ),
        "sensor_msgs/msg/CompressedImage" => deps(
            "std_msgs/Header header\nstring format\nuint8[] data\n",
            &[HEADER, TIME],
        ),
        "sensor_msgs/msg/CameraInfo" => deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
            &[
                HEADER,
                TIME,
                "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
            ],
        ),
        "sensor_msgs/msg/JointState" => deps(
            "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
            &[HEADER, TIME],
        ),
        "tf2_msgs/msg/TFMessage" => deps(
            "geometry_msgs/TransformStamped[] transforms\n",
            &[
                "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
                HEADER,
                TIME,
                "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
                "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n",
                "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
            ],
        ),
        "vision_msgs/msg/LabelInfo" => deps(
            "std_msgs/Header header\nvision_msgs/VisionClass[] class_map\nfloat32 threshold\n",
            &[
                HEADER,
                TIME,
                "MSG: vision_msgs/VisionClass\nuint16 class_id\nstring class_name\n",
            ],
        ),
        "std_msgs/msg/String" => "string data\n".to_owned(),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cdr_aligns_from_the_payload_start() {
        let mut c = Cdr::new();
        c.u8(1).u32(2).u8(3).f64(4.0);
        let b = c.finish();
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        // u8 at 0, u32 at 4, u8 at 8, f64 at 16 (payload offsets).
        assert_eq!(b.len(), 4 + 24);
        assert_eq!(&b[8..12], &2u32.to_le_bytes());
        assert_eq!(&b[20..28], &4.0f64.to_le_bytes());
    }

    #[test]
    fn strings_carry_length_and_nul() {
        let b = string("pick");
        assert_eq!(&b[4..8], &5u32.to_le_bytes());
        assert_eq!(&b[8..], b"pick\0");
    }

    #[test]
    fn every_contract_type_has_a_schema() {
        for t in [
            "sensor_msgs/msg/Image",
            "sensor_msgs/msg/CompressedImage",
            "sensor_msgs/msg/CameraInfo",
            "sensor_msgs/msg/JointState",
            "tf2_msgs/msg/TFMessage",
            "vision_msgs/msg/LabelInfo",
            "std_msgs/msg/String",
        ] {
            assert!(schema(t).is_some(), "{t}");
        }
        assert!(
            schema("tf2_msgs/msg/TFMessage")
                .unwrap()
                .contains("MSG: geometry_msgs/Quaternion")
        );
    }
}
