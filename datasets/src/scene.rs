//! The scene of one episode, drawn from its seed: parts at random poses
//! (placements first, attached parts on their parents), two distractors,
//! instance ids drawn anew (as real segmenters do), and the cameras around
//! the table. The draw order is the seed's contract: the same seed gives
//! the same scene, so it must not change.

use mp_library::Pose;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::render::Camera;
use crate::session::Options;
use crate::tasks::Task;
use crate::{Mesh, Rng};

pub(crate) fn t(x: f64, y: f64, z: f64) -> Pose {
    Pose::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

pub(crate) fn yaw(a: f64) -> Pose {
    Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a),
    )
}

/// The rig's cameras by position around the table (`Options::cameras`
/// takes the first N).
pub const CAMERA_NAMES: [&str; 4] = ["front", "left", "right", "back"];

/// What is on the table and who watches it.
pub(crate) struct Scene {
    /// Every part's initial pose, world frame, in the task's part order.
    pub poses: Vec<Pose>,
    pub distractors: Vec<(Mesh, Pose)>,
    /// Instance ids, in the task's part order.
    pub ids: Vec<u16>,
    pub gripper_id: u16,
    pub distractor_ids: [u16; 2],
    pub cameras: Vec<Camera>,
}

/// A spot in the square of half-width `half` at least `gap` from every
/// spot taken so far (the last try after 200, if the table is crowded),
/// recorded as taken.
fn free_spot(rng: &mut Rng, placed: &mut Vec<[f64; 2]>, half: f64, gap: f64) -> [f64; 2] {
    let mut xy = [0.0, 0.0];
    for _ in 0..200 {
        xy = [rng.range(-half, half), rng.range(-half, half)];
        if placed.iter().all(|q| (q[0] - xy[0]).hypot(q[1] - xy[1]) > gap) {
            break;
        }
    }
    placed.push(xy);
    xy
}

impl Scene {
    pub(crate) fn draw(task: &Task, opts: &Options, rng: &mut Rng) -> Scene {
        // Scene: parts at random poses, placements first; attached parts where
        // their placement is; two distractors.
        let mut poses: Vec<Pose> = vec![Pose::identity(); task.parts.len()];
        let mut placed: Vec<[f64; 2]> = Vec::new();
        let placements: Vec<&str> = task.steps.iter().map(|s| s.placement).collect();
        let mut order: Vec<usize> = (0..task.parts.len()).collect();
        order.sort_by_key(|&i| !placements.contains(&task.parts[i].name));
        for i in order {
            let name = task.parts[i].name;
            if let Some((_, parent, rel)) = task.attached.iter().find(|a| a.0 == name) {
                let p = task.parts.iter().position(|q| q.name == *parent).unwrap_or(0);
                poses[i] = poses[p] * rel;
                continue;
            }
            let xy = free_spot(rng, &mut placed, 0.2, 0.17);
            let a = if task.name == "open-door" {
                rng.range(-0.4, 0.4)
            } else {
                rng.range(-std::f64::consts::PI, std::f64::consts::PI)
            };
            poses[i] = t(xy[0], xy[1], 0.0) * yaw(a);
        }
        let mut distractors: Vec<(Mesh, Pose)> = Vec::new();
        for _ in 0..2 {
            let mut m = Mesh {
                texture: 0.025,
                ..Default::default()
            };
            let (sx, sy, sz) = (
                rng.range(0.015, 0.03),
                rng.range(0.015, 0.03),
                rng.range(0.01, 0.03),
            );
            let color = [
                rng.range(40.0, 230.0) as u8,
                rng.range(40.0, 230.0) as u8,
                rng.range(40.0, 230.0) as u8,
            ];
            m.add_box([0.0, 0.0, sz], [sx, sy, sz], color);
            let xy = free_spot(rng, &mut placed, 0.27, 0.14);
            distractors.push((m, t(xy[0], xy[1], 0.0) * yaw(rng.range(-3.0, 3.0))));
        }
        // Instance ids drawn anew per episode, as real segmenters do.
        let id_max: u16 = if opts.mask16 { 60_000 } else { 250 };
        let mut ids: Vec<u16> = Vec::new();
        while ids.len() < task.parts.len() + 3 {
            let id = 1 + rng.below(id_max as usize) as u16;
            if !ids.contains(&id) {
                ids.push(id);
            }
        }
        let gripper_id = ids[task.parts.len()];
        let distractor_ids = [ids[task.parts.len() + 1], ids[task.parts.len() + 2]];

        // Cameras around the table.
        let cameras: Vec<Camera> = (0..opts.cameras)
            .map(|k| {
                let az =
                    2.0 * std::f64::consts::PI * k as f64 / opts.cameras as f64 + 0.4 + rng.range(-0.1, 0.1);
                let (r, z) = (0.78, 0.55 + rng.range(-0.05, 0.05));
                Camera::look_at(
                    CAMERA_NAMES[k],
                    [r * az.cos(), r * az.sin(), z],
                    [0.0, 0.0, 0.05],
                    opts.width,
                    opts.height,
                    58.0,
                )
            })
            .collect();
        // Drawn for the whole rig first, so the scene is the full rig's.
        let mut cameras = cameras;
        if let Some(only) = &opts.only_cameras {
            cameras.retain(|c| only.contains(&c.name));
        }

        Scene {
            poses,
            distractors,
            ids,
            gripper_id,
            distractor_ids,
            cameras,
        }
    }
}
