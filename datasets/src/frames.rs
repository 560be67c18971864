//! Image folders as a ROS 2 session (`mp-datasets pack-frames`): colour and
//! depth image files, the intrinsics and a camera pose become one MCAP
//! recording with the contract's topics, so that captures made without a
//! robot (TUM, Redwood, a phone's RGB-D app, PCL's test frames) can be
//! segmented and inspected like a session.
//!
//! One camera, `/camera`: `color/image_raw` (rgb8), `aligned_depth_to_color/
//! image_raw` (16UC1, millimetres), `color/camera_info`, and the pose on
//! `/tf_static` (world → `camera_color_optical_frame`). The frames are
//! stamped `1 / fps` apart.

use std::path::{Path, PathBuf};

use mp_library::Pose;

use crate::recording::{Recording, RecordingError};
use crate::ros::{self, Stamp, Transform};

/// Pinhole intrinsics and the depth images' unit, as `intrinsics.json`
/// holds them (`{"fx":…, "fy":…, "cx":…, "cy":…, "depth_scale":…}`).
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Metres per depth unit (0.001 for millimetres).
    #[serde(default = "millimetres")]
    pub depth_scale: f64,
}

fn millimetres() -> f64 {
    0.001
}

#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    #[error("{path}: {message}")]
    Image { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Intrinsics { path: PathBuf, message: String },
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("no frames to pack")]
    Empty,
    #[error("frame {frame} is {}x{}, the first {}x{}: one camera has one size", got.0, got.1, want.0, want.1)]
    Size {
        frame: usize,
        got: (u32, u32),
        want: (u32, u32),
    },
}

/// One frame's colour (rgb8, row-major) and depth (metres, 0 = none).
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
}

impl Intrinsics {
    pub fn read(path: &Path) -> Result<Self, FramesError> {
        let bad = |message: String| FramesError::Intrinsics {
            path: path.to_owned(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let k: Intrinsics = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let ok = [k.fx, k.fy].iter().all(|f| f.is_finite() && *f > 0.0)
            && k.cx.is_finite()
            && k.cy.is_finite()
            && k.depth_scale.is_finite()
            && k.depth_scale > 0.0;
        if !ok {
            return Err(bad("fx, fy and depth_scale must be positive and finite".into()));
        }
        Ok(k)
    }
}

/// Reads a colour image (any 8-bit format the image crate decodes here:
/// PNG, JPEG) and a 16-bit grey depth PNG of the same size.
pub fn read_frame(color: &Path, depth: &Path, depth_scale: f64) -> Result<Frame, FramesError> {
    let open = |p: &Path| {
        image::ImageReader::open(p)
            .and_then(|r| r.with_guessed_format())
            .map_err(|e| FramesError::Image {
                path: p.to_owned(),
                message: e.to_string(),
            })?
            .decode()
            .map_err(|e| FramesError::Image {
                path: p.to_owned(),
                message: e.to_string(),
            })
    };
    let c = open(color)?.to_rgb8();
    let d = match open(depth)? {
        image::DynamicImage::ImageLuma16(d) => d,
        other => {
            return Err(FramesError::Image {
                path: depth.to_owned(),
                message: format!("depth must be 16-bit grey, got {:?}", other.color()),
            });
        }
    };
    if c.dimensions() != d.dimensions() {
        return Err(FramesError::Image {
            path: depth.to_owned(),
            message: format!(
                "depth is {}x{}, its colour image {} is {}x{}",
                d.width(),
                d.height(),
                color.display(),
                c.width(),
                c.height()
            ),
        });
    }
    Ok(Frame {
        width: c.width(),
        height: c.height(),
        rgb: c.into_raw(),
        depth: d
            .into_raw()
            .iter()
            .map(|&v| (v as f64 * depth_scale) as f32)
            .collect(),
    })
}

/// The camera-frame points of a frame's depth, every `stride`-th pixel.
pub fn points(f: &Frame, k: &Intrinsics, stride: usize) -> Vec<[f64; 3]> {
    let w = f.width as usize;
    (0..f.depth.len())
        .step_by(stride.max(1))
        .filter(|&i| f.depth[i] > 0.0)
        .map(|i| {
            let (u, v, z) = ((i % w) as f64, (i / w) as f64, f.depth[i] as f64);
            [(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z]
        })
        .collect()
}

/// Writes `frames` as one recording at `out`, the camera at `pose`
/// (world from its optical frame), `1 / fps` seconds apart.
pub fn pack(
    frames: &[Frame],
    k: &Intrinsics,
    pose: &Pose,
    fps: f64,
    task: Option<&str>,
    out: &Path,
) -> Result<(), FramesError> {
    let first = frames.first().ok_or(FramesError::Empty)?;
    let (w, h) = (first.width, first.height);
    if let Some((n, f)) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| (f.width, f.height) != (w, h))
    {
        return Err(FramesError::Size {
            frame: n,
            got: (f.width, f.height),
            want: (w, h),
        });
    }
    let mut rec = Recording::create(out, true)?;
    let frame_id = "camera_color_optical_frame";
    let q = pose.rotation.coords;
    let t = pose.translation.vector;
    let start = Stamp::from_secs(1.0);
    rec.write(
        "/tf_static",
        "tf2_msgs/msg/TFMessage",
        start,
        &ros::tf_message(
            start,
            &[Transform {
                parent: "world",
                child: frame_id,
                translation: [t.x, t.y, t.z],
                rotation: [q.x, q.y, q.z, q.w],
            }],
        ),
    )?;
    if let Some(task) = task {
        rec.write("/task", "std_msgs/msg/String", start, &ros::string(task))?;
    }
    let kk = [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0];
    let dt = 1.0 / fps.max(1e-3);
    for (n, f) in frames.iter().enumerate() {
        let stamp = Stamp::from_secs(1.0 + n as f64 * dt);
        rec.write(
            "/camera/color/camera_info",
            "sensor_msgs/msg/CameraInfo",
            stamp,
            &ros::camera_info(stamp, frame_id, w, h, &kk),
        )?;
        rec.write(
            "/camera/color/image_raw",
            "sensor_msgs/msg/Image",
            stamp,
            &ros::image(stamp, frame_id, f.width, f.height, "rgb8", f.width * 3, &f.rgb),
        )?;
        let mm: Vec<u8> = f
            .depth
            .iter()
            .flat_map(|&z| ((z as f64 * 1000.0).round().clamp(0.0, 65535.0) as u16).to_le_bytes())
            .collect();
        rec.write(
            "/camera/aligned_depth_to_color/image_raw",
            "sensor_msgs/msg/Image",
            stamp,
            &ros::image(stamp, frame_id, f.width, f.height, "16UC1", f.width * 2, &mm),
        )?;
    }
    rec.finish(false)?;
    Ok(())
}
