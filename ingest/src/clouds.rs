//! Segmented, world-frame point clouds from a recording's frame sets:
//! every camera's depth deprojected with its K and TF pose, split by the
//! instance mask, colored, fused over cameras, cropped and voxelised.
//!
//! Each point also gets a unit vector toward the camera that saw it, stored
//! as the cloud's normals: registration re-estimates normals by PCA and uses
//! these only for their sign, which is what makes FPFH comparable between
//! a demo and a new scene.

use std::collections::BTreeMap;

use mp_library::{PointCloud, voxel_downsample};
use nalgebra::{Point3, Vector3};

use crate::messages::{self, Nanos};
use crate::profile::Profile;
use crate::session::Session;

/// The images of one camera nearest to a time.
struct Shot {
    color: Option<(u64, Vec<u8>)>,
    depth: Option<(u64, Vec<u8>)>,
    mask: Option<(u64, Vec<u8>)>,
}

/// Half-width of the window searched for each camera's images around a
/// requested time: unsynchronised cameras at 5 Hz are at most 0.1 s away.
const WINDOW: Nanos = 150_000_000;

/// Per requested time: instance id → fused, voxelised cloud. Warnings
/// (missing images, size mismatches, unknown encodings) go to `warnings`.
pub fn observe(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    voxel: f64,
    warnings: &mut Vec<String>,
) -> Vec<BTreeMap<u32, PointCloud>> {
    let mut wanted: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
    for (c, cam) in session.cameras.iter().enumerate() {
        wanted.insert(cam.topics.color.as_str(), (c, 0));
        wanted.insert(cam.topics.depth.as_str(), (c, 1));
        wanted.insert(cam.topics.mask.as_str(), (c, 2));
    }
    let mut shots: Vec<Vec<Shot>> = times
        .iter()
        .map(|_| {
            session
                .cameras
                .iter()
                .map(|_| Shot {
                    color: None,
                    depth: None,
                    mask: None,
                })
                .collect()
        })
        .collect();
    for file in &session.files {
        let Ok(f) = std::fs::File::open(file) else {
            continue;
        };
        // SAFETY: read-only map; the mcap reader bounds-checks every record.
        // A file truncated while mapped raises SIGBUS (the process dies):
        // recordings must not change while they are read.
        let Ok(map) = (unsafe { memmap2::Mmap::map(&f) }) else {
            continue;
        };
        let mut take = |msg: &mcap::Message| {
            let Some(&(c, kind)) = wanted.get(msg.channel.topic.as_str()) else {
                return;
            };
            for (k, &t) in times.iter().enumerate() {
                if msg.log_time + WINDOW < t || msg.log_time > t + WINDOW {
                    continue;
                }
                let d = msg.log_time.abs_diff(t);
                let slot = match kind {
                    0 => &mut shots[k][c].color,
                    1 => &mut shots[k][c].depth,
                    _ => &mut shots[k][c].mask,
                };
                if slot.as_ref().is_none_or(|s| d < s.0) {
                    *slot = Some((d, msg.data.to_vec()));
                }
            }
        };
        // With a summary, only the chunks whose time range meets a wanted
        // frame are decompressed (a handful, not the whole recording);
        // without one (a recording cut off by a crash), a linear scan.
        let summary = mcap::Summary::read(&map)
            .ok()
            .flatten()
            .filter(|s| !s.chunk_indexes.is_empty());
        if let Some(summary) = summary {
            for ci in &summary.chunk_indexes {
                let near = times
                    .iter()
                    .any(|&t| ci.message_start_time <= t + WINDOW && ci.message_end_time + WINDOW >= t);
                if !near {
                    continue;
                }
                // A damaged chunk loses its frames; the warning about a
                // missing image names the camera and time.
                let _ = crate::session::chunk_messages(&map, &summary, ci, &mut take);
            }
            continue;
        }
        let Ok(stream) =
            mcap::MessageStream::new_with_options(&map, mcap::read::Options::IgnoreEndMagic.into())
        else {
            continue;
        };
        for msg in stream {
            let Ok(msg) = msg else { break };
            take(&msg);
        }
    }
    times
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            let mut parts: BTreeMap<u32, PointCloud> = BTreeMap::new();
            for (c, cam) in session.cameras.iter().enumerate() {
                let shot = &shots[k][c];
                let (Some(depth), Some(mask)) = (&shot.depth, &shot.mask) else {
                    warnings.push(format!(
                        "camera '{}': no depth or mask image within 0.15 s of t = {:.3} s",
                        cam.name,
                        session.rel(t)
                    ));
                    continue;
                };
                if let Err(w) = deproject(
                    session,
                    profile,
                    cam,
                    &depth.1,
                    &mask.1,
                    shot.color.as_ref().map(|c| c.1.as_slice()),
                    &mut parts,
                ) {
                    warnings.push(format!(
                        "camera '{}' at t = {:.3} s: {w}",
                        cam.name,
                        session.rel(t)
                    ));
                }
            }
            parts
                .into_iter()
                .map(|(id, c)| (id, voxel_downsample(&crop(c, profile), voxel)))
                .filter(|(_, c)| !c.is_empty())
                .collect()
        })
        .collect()
}

fn crop(c: PointCloud, profile: &Profile) -> PointCloud {
    let Some(ws) = &profile.workspace else { return c };
    let keep: Vec<usize> = (0..c.len())
        .filter(|&i| {
            let p = c.points[i];
            (0..3).all(|k| p[k] as f64 >= ws.min[k] && p[k] as f64 <= ws.max[k])
        })
        .collect();
    c.select(&keep)
}

fn u16_at(b: &[u8], i: usize, big: bool) -> u16 {
    let a = [b[2 * i], b[2 * i + 1]];
    if big {
        u16::from_be_bytes(a)
    } else {
        u16::from_le_bytes(a)
    }
}

fn u32_at(b: &[u8], i: usize, big: bool) -> u32 {
    let a = [b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]];
    if big {
        u32::from_be_bytes(a)
    } else {
        u32::from_le_bytes(a)
    }
}

#[allow(clippy::too_many_arguments)]
fn deproject(
    session: &Session,
    profile: &Profile,
    cam: &crate::session::CameraStreams,
    depth_msg: &[u8],
    mask_msg: &[u8],
    color_msg: Option<&[u8]>,
    parts: &mut BTreeMap<u32, PointCloud>,
) -> Result<(), String> {
    let info = cam.info.as_ref().ok_or("no CameraInfo")?;
    let depth = messages::image(depth_msg).map_err(|e| format!("{}: {e}", cam.topics.depth))?;
    let mask = messages::image(mask_msg).map_err(|e| format!("{}: {e}", cam.topics.mask))?;
    let (w, h) = (depth.width as usize, depth.height as usize);
    if mask.width != depth.width || mask.height != depth.height {
        return Err(format!(
            "mask {}x{} does not match depth {}x{}; camera skipped",
            mask.width, mask.height, depth.width, depth.height
        ));
    }
    let frame = if depth.frame_id.is_empty() {
        info.frame_id.clone()
    } else {
        depth.frame_id.clone()
    };
    let pose = session
        .tf
        .lookup(profile.world(), &frame, depth.stamp)
        .map_err(|e| e.to_string())?;
    let cam_origin = pose.translation.vector;
    let scale = profile.depth_scale();
    let z_at = |i: usize| -> Option<f64> {
        let (v, u) = (i / w, i % w);
        let row = &depth.data.get(v * depth.step as usize..)?;
        let z = match depth.encoding.as_str() {
            "16UC1" | "mono16" => u16_at(row, u, depth.big_endian) as f64 * scale,
            "32FC1" => f32::from_bits(u32_at(row, u, depth.big_endian)) as f64,
            _ => return None,
        };
        (z.is_finite() && z > 0.0).then_some(z)
    };
    if !matches!(depth.encoding.as_str(), "16UC1" | "mono16" | "32FC1") {
        return Err(format!(
            "{}: depth encoding '{}' is not 16UC1 or 32FC1",
            cam.topics.depth, depth.encoding
        ));
    }
    let id_at = |i: usize| -> Option<u32> {
        let (v, u) = (i / w, i % w);
        let row = mask.data.get(v * mask.step as usize..)?;
        Some(match mask.encoding.as_str() {
            "mono8" | "8UC1" => *row.get(u)? as u32,
            "mono16" | "16UC1" => {
                if row.len() < 2 * u + 2 {
                    return None;
                }
                u16_at(row, u, mask.big_endian) as u32
            }
            "32SC1" => {
                if row.len() < 4 * u + 4 {
                    return None;
                }
                u32_at(row, u, mask.big_endian)
            }
            _ => return None,
        })
    };
    if !matches!(
        mask.encoding.as_str(),
        "mono8" | "8UC1" | "mono16" | "16UC1" | "32SC1"
    ) {
        return Err(format!(
            "{}: mask encoding '{}' is not mono8, mono16 or 32SC1",
            cam.topics.mask, mask.encoding
        ));
    }
    let color = color_msg
        .and_then(|b| messages::image(b).ok())
        .filter(|c| c.width == depth.width && c.height == depth.height);
    let rgb_at = |i: usize| -> Option<[u8; 3]> {
        let c = color.as_ref()?;
        let (v, u) = (i / w, i % w);
        let row = c.data.get(v * c.step as usize..)?;
        let px = |n: usize| row.get(u * n..u * n + n);
        Some(match c.encoding.as_str() {
            "rgb8" => px(3).map(|p| [p[0], p[1], p[2]])?,
            "bgr8" => px(3).map(|p| [p[2], p[1], p[0]])?,
            "rgba8" => px(4).map(|p| [p[0], p[1], p[2]])?,
            "bgra8" => px(4).map(|p| [p[2], p[1], p[0]])?,
            "mono8" => px(1).map(|p| [p[0], p[0], p[0]])?,
            _ => return None,
        })
    };
    let (fx, fy, cx, cy) = (info.k[0], info.k[4], info.k[2], info.k[5]);
    for i in 0..w * h {
        let Some(id) = id_at(i) else { continue };
        if id == 0 {
            continue;
        }
        let Some(z) = z_at(i) else { continue };
        let (v, u) = ((i / w) as f64, (i % w) as f64);
        let pc = Point3::new((u - cx) / fx * z, (v - cy) / fy * z, z);
        let pw = pose * pc;
        let toward: Vector3<f64> = (cam_origin - pw.coords).normalize();
        let part = parts.entry(id).or_insert_with(|| PointCloud {
            points: Vec::new(),
            colors: Some(Vec::new()),
            normals: Some(Vec::new()),
        });
        part.points.push([pw.x as f32, pw.y as f32, pw.z as f32]);
        if let Some(n) = part.normals.as_mut() {
            n.push([toward.x as f32, toward.y as f32, toward.z as f32]);
        }
        match (rgb_at(i), part.colors.as_mut()) {
            (Some(c), Some(cs)) => cs.push(c),
            _ => part.colors = None,
        }
    }
    Ok(())
}

/// The built-in gripper as a cloud in its TCP frame (z: approach, y: the
/// fingers' closing direction): a palm and two open fingers, 2 mm apart.
pub fn gripper_model() -> PointCloud {
    let mut pts = Vec::new();
    let mut boxes = vec![([0.0, 0.0, -0.075], [0.012, 0.055, 0.02])];
    for s in [-1.0, 1.0] {
        boxes.push(([0.0, s * 0.045, -0.03], [0.009, 0.005, 0.027]));
    }
    let step = 0.002;
    for (c, h) in boxes {
        let n: Vec<usize> = h.iter().map(|x: &f64| (2.0 * x / step).ceil() as usize).collect();
        for i in 0..=n[0] {
            for j in 0..=n[1] {
                for k in 0..=n[2] {
                    let on_face = i == 0 || j == 0 || k == 0 || i == n[0] || j == n[1] || k == n[2];
                    if !on_face {
                        continue;
                    }
                    let p = [
                        c[0] - h[0] + 2.0 * h[0] * i as f64 / n[0] as f64,
                        c[1] - h[1] + 2.0 * h[1] * j as f64 / n[1] as f64,
                        c[2] - h[2] + 2.0 * h[2] * k as f64 / n[2] as f64,
                    ];
                    pts.push([p[0] as f32, p[1] as f32, p[2] as f32]);
                }
            }
        }
    }
    let mut c = PointCloud::from_points(pts);
    c.colors = Some(vec![[80, 80, 85]; c.len()]);
    c
}

/// Smallest distance between any point of `a` and any point of `b`.
pub fn cloud_distance(a: &PointCloud, b: &PointCloud) -> f64 {
    let mut best = f64::INFINITY;
    for p in &a.points {
        for q in &b.points {
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            best = best.min(d as f64);
        }
    }
    best.sqrt()
}
