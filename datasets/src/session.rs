//! One simulated demonstration, start to finish: a randomised scene, a
//! scripted expert with a floating two-finger gripper, RGB-D cameras, and
//! everything written as a ROS 2 MCAP recording with a ground-truth sidecar.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mp_library::{Phase, Pose};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::defects::{self, Defects};
use crate::recording::{Recording, RecordingError};
use crate::render::{Camera, Floor, Frame, Instance, SceneMesh};
use crate::ros::{self, Stamp, Transform};
use crate::tasks::Task;
use crate::truth::{CameraTruth, KeyframeTruth, StepTruth, Truth, rows};
use crate::{Mesh, Rng};
use crate::{compressed, foxglove};

/// How a session is recorded; every option exercises a part of the
/// recording contract.
#[derive(Clone, Debug)]
pub struct Options {
    pub cameras: usize,
    pub width: u32,
    pub height: u32,
    /// "rgb8" or "bgr8".
    pub color_encoding: String,
    /// "16UC1" (mm) or "32FC1" (m).
    pub depth_encoding: String,
    /// 8 or 16-bit instance masks.
    pub mask16: bool,
    /// Publish /keyframes annotations.
    pub keyframes: bool,
    /// Non-default topic names and frames, with a session profile written
    /// beside the recording.
    pub profile: bool,
    /// rosbag2 directory layout (metadata.yaml + .mcap).
    pub rosbag2: bool,
    /// Depth noise and dropouts (off: the ground truth for surface tests).
    pub noise: bool,
    pub camera_hz: f64,
    pub state_hz: f64,
    /// Extra seconds with the robot at home before the first step (long
    /// sessions for throughput benchmarks). Default 0.
    pub hold: f64,
    /// Uncompressed chunks (`ros2 bag record` without a compression
    /// preset) instead of zstd.
    pub uncompressed: bool,
    /// Calibration error, mask bleed and flying pixels (default: none).
    pub defects: Defects,
    /// image_transport's compressed topics instead of raw images: jpeg
    /// colour (quality 90), png masks, `compressedDepth png` depth.
    pub compressed: bool,
    /// Foxglove's protobuf schemas for images, calibrations and transforms,
    /// and the gripper opening as JSON on `/gripper` (named in a profile
    /// written beside the recording); labels, task and keyframes stay ROS 2.
    pub foxglove: bool,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            cameras: 3,
            width: 320,
            height: 240,
            color_encoding: "rgb8".into(),
            depth_encoding: "16UC1".into(),
            mask16: false,
            keyframes: false,
            profile: false,
            rosbag2: false,
            noise: true,
            camera_hz: 5.0,
            state_hz: 30.0,
            hold: 0.0,
            uncompressed: false,
            defects: Defects::default(),
            compressed: false,
            foxglove: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error("unknown task '{0}' (mp-datasets list shows the tasks)")]
    UnknownTask(String),
    #[error("invalid option: {0}")]
    Option(String),
}

const OPEN: f64 = 0.08;
const HOLD: f64 = 0.02;

fn t(x: f64, y: f64, z: f64) -> Pose {
    Pose::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

fn yaw(a: f64) -> Pose {
    Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a),
    )
}

fn smooth(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

fn interpolate(a: &Pose, b: &Pose, s: f64) -> Pose {
    let s = smooth(s);
    let tr = a.translation.vector.lerp(&b.translation.vector, s);
    Pose::from_parts(Translation3::from(tr), a.rotation.slerp(&b.rotation, s))
}

/// The gripper at a given opening, in the TCP frame (z: approach, y: the
/// fingers' closing direction).
pub fn gripper_mesh(opening: f64) -> Mesh {
    let mut m = Mesh {
        texture: 0.0,
        ..Default::default()
    };
    m.add_box([0.0, 0.0, -0.075], [0.012, 0.055, 0.02], [70, 70, 75]);
    for s in [-1.0, 1.0] {
        m.add_box(
            [0.0, s * (opening / 2.0 + 0.005), -0.03],
            [0.009, 0.005, 0.027],
            [90, 90, 95],
        );
    }
    m
}

/// What moves during the episode.
enum Motion {
    /// TCP from one pose to another.
    Move(Pose, Pose),
    /// The held object turns about the step's hinge from one angle share
    /// to another (0 = start, 1 = goal).
    Turn(f64, f64),
    Hold(Pose),
}

struct Segment {
    start: f64,
    duration: f64,
    motion: Motion,
    opening: (f64, f64),
    carrying: Option<(usize, usize)>,
}

/// Topic and frame names for a session (defaults, or the profile's).
pub struct Naming {
    pub world: String,
    pub tcp: String,
    pub profile: bool,
}

impl Naming {
    fn camera(&self, cam: &str, what: &str) -> String {
        if self.profile {
            let short = match what {
                "color" => "rgb",
                "depth" => "depth",
                "info" => "info",
                _ => "seg",
            };
            format!("/sim/{cam}/{short}")
        } else {
            match what {
                "color" => format!("/{cam}/color/image_raw"),
                "depth" => format!("/{cam}/aligned_depth_to_color/image_raw"),
                "info" => format!("/{cam}/color/camera_info"),
                _ => format!("/{cam}/mask"),
            }
        }
    }
    /// A camera's image topic as recorded: image_transport appends
    /// `/compressed` (`/compressedDepth` for depth) to the raw topic.
    fn image_topic(&self, cam: &str, what: &str, compressed: bool) -> String {
        let base = self.camera(cam, what);
        match (compressed, what) {
            (false, _) | (_, "info") => base,
            (true, "depth") => format!("{base}/compressedDepth"),
            (true, _) => format!("{base}/compressed"),
        }
    }
    fn topic(&self, name: &str) -> String {
        if self.profile {
            format!("/sim{name}")
        } else {
            name.to_owned()
        }
    }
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

/// Simulates one episode of `task` and writes it under `out`; returns the
/// recording's path (a file, or the rosbag2 directory).
pub fn generate(task: &Task, seed: u64, opts: &Options, out: &Path) -> Result<PathBuf, SessionError> {
    if !(1..=4).contains(&opts.cameras) {
        return Err(SessionError::Option(format!(
            "--cameras must be 1 to 4, got {}",
            opts.cameras
        )));
    }
    if !(128..=640).contains(&opts.width) || !(128..=480).contains(&opts.height) {
        return Err(SessionError::Option(format!(
            "resolution must be 128x128 to 640x480, got {}x{}",
            opts.width, opts.height
        )));
    }
    let mut rng = Rng::new(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ task.name.len() as u64);
    let naming = Naming {
        world: if opts.profile {
            "map".into()
        } else {
            "world".into()
        },
        tcp: if opts.profile {
            "gripper_tcp".into()
        } else {
            "tcp".into()
        },
        profile: opts.profile,
    };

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
        let xy = free_spot(&mut rng, &mut placed, 0.2, 0.17);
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
        let xy = free_spot(&mut rng, &mut placed, 0.27, 0.14);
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
            let az = 2.0 * std::f64::consts::PI * k as f64 / opts.cameras as f64 + 0.4 + rng.range(-0.1, 0.1);
            let (r, z) = (0.78, 0.55 + rng.range(-0.05, 0.05));
            let names = ["front", "left", "right", "back"];
            Camera::look_at(
                names[k],
                [r * az.cos(), r * az.sin(), z],
                [0.0, 0.0, 0.05],
                opts.width,
                opts.height,
                58.0,
            )
        })
        .collect();

    // The expert's script.
    let home = t(0.0, 0.0, 0.42)
        * Pose::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
    let mut segs: Vec<Segment> = Vec::new();
    let mut clock = 0.0;
    let mut tcp = home;
    let push = |segs: &mut Vec<Segment>,
                clock: &mut f64,
                duration: f64,
                motion: Motion,
                opening: (f64, f64),
                carrying| {
        segs.push(Segment {
            start: *clock,
            duration,
            motion,
            opening,
            carrying,
        });
        *clock += duration;
    };
    push(
        &mut segs,
        &mut clock,
        0.5 + opts.hold.max(0.0),
        Motion::Hold(tcp),
        (OPEN, OPEN),
        None,
    );
    let mut step_truth = Vec::new();
    let mut object_poses = poses.clone();
    for (si, step) in task.steps.iter().enumerate() {
        let oi = task.parts.iter().position(|p| p.name == step.object).unwrap_or(0);
        let pi = task
            .parts
            .iter()
            .position(|p| p.name == step.placement)
            .unwrap_or(0);
        let pick = object_poses[oi] * step.grasp;
        let goal_obj = object_poses[pi] * step.goal;
        let place = goal_obj * step.grasp;
        let back = t(0.0, 0.0, -0.1);
        let mut kf = BTreeMap::new();
        push(
            &mut segs,
            &mut clock,
            1.5,
            Motion::Move(tcp, pick * back),
            (OPEN, OPEN),
            None,
        );
        push(
            &mut segs,
            &mut clock,
            1.0,
            Motion::Move(pick * back, pick),
            (OPEN, OPEN),
            None,
        );
        push(&mut segs, &mut clock, 0.3, Motion::Hold(pick), (OPEN, OPEN), None);
        kf.insert(
            Phase::Pick.name().to_owned(),
            KeyframeTruth {
                time: clock + 0.3,
                tcp_world: rows(&pick),
            },
        );
        push(&mut segs, &mut clock, 0.6, Motion::Hold(pick), (OPEN, HOLD), None);
        let carry = Some((oi, si));
        // To the preplace pose (turning about the hinge, or lifting and
        // flying), a pause there (the preplace keyframe), then the final
        // approach to the place pose.
        let (preplace, final_motion, final_duration) = if step.hinge.is_some() {
            let preplace = hinge_tcp(task, si, &object_poses, 0.8);
            push(
                &mut segs,
                &mut clock,
                2.0,
                Motion::Turn(0.0, 0.8),
                (HOLD, HOLD),
                carry,
            );
            (preplace, Motion::Turn(0.8, 1.0), 0.8)
        } else {
            let lift = t(0.0, 0.0, 0.12) * pick;
            let preplace = t(0.0, 0.0, 0.08) * place;
            push(
                &mut segs,
                &mut clock,
                1.0,
                Motion::Move(pick, lift),
                (HOLD, HOLD),
                carry,
            );
            push(
                &mut segs,
                &mut clock,
                1.5,
                Motion::Move(lift, preplace),
                (HOLD, HOLD),
                carry,
            );
            (preplace, Motion::Move(preplace, place), 1.0)
        };
        push(
            &mut segs,
            &mut clock,
            0.6,
            Motion::Hold(preplace),
            (HOLD, HOLD),
            carry,
        );
        kf.insert(
            Phase::Preplace.name().to_owned(),
            KeyframeTruth {
                time: clock - 0.3,
                tcp_world: rows(&preplace),
            },
        );
        push(
            &mut segs,
            &mut clock,
            final_duration,
            final_motion,
            (HOLD, HOLD),
            carry,
        );
        kf.insert(
            Phase::Place.name().to_owned(),
            KeyframeTruth {
                time: clock + 0.3,
                tcp_world: rows(&place),
            },
        );
        push(
            &mut segs,
            &mut clock,
            0.6,
            Motion::Hold(place),
            (HOLD, OPEN),
            None,
        );
        push(
            &mut segs,
            &mut clock,
            0.8,
            Motion::Move(place, place * back),
            (OPEN, OPEN),
            None,
        );
        tcp = place * back;
        object_poses[oi] = goal_obj;
        step_truth.push(StepTruth {
            step: si + 1,
            object: step.object.into(),
            placement: step.placement.into(),
            keyframes: kf,
        });
    }
    push(
        &mut segs,
        &mut clock,
        0.5 + opts.hold.max(0.0),
        Motion::Hold(tcp),
        (OPEN, OPEN),
        None,
    );
    let duration = clock;

    // State at time s: TCP pose, opening, and every part's pose.
    let state = |s: f64| -> (Pose, f64, Vec<Pose>) {
        let mut parts = poses.clone();
        let mut tcp = home;
        let mut opening = OPEN;
        for seg in &segs {
            let u = ((s - seg.start) / seg.duration).clamp(0.0, 1.0);
            if s < seg.start {
                break;
            }
            opening = seg.opening.0 + (seg.opening.1 - seg.opening.0) * u;
            tcp = match &seg.motion {
                Motion::Move(a, b) => interpolate(a, b, u),
                Motion::Hold(p) => *p,
                Motion::Turn(a, b) => {
                    let (_, si) = seg.carrying.unwrap_or((0, 0));
                    hinge_tcp(
                        task,
                        si,
                        &parts_at_step(task, &poses, si),
                        a + (b - a) * smooth(u),
                    )
                }
            };
            if let Some((oi, si)) = seg.carrying {
                parts[oi] = tcp * task.steps[si].grasp.inverse();
            }
        }
        // Objects released earlier stay at their goals.
        let mut settled = poses.clone();
        for (si, step) in task.steps.iter().enumerate() {
            let oi = task.parts.iter().position(|p| p.name == step.object).unwrap_or(0);
            let pi = task
                .parts
                .iter()
                .position(|p| p.name == step.placement)
                .unwrap_or(0);
            // Released when the gripper starts opening, 0.3 s before the
            // place keyframe (the midpoint of the opening).
            let release = step_truth[si].keyframes[Phase::Place.name()].time - 0.3;
            if s >= release - 1e-9 {
                settled[oi] = settled[pi] * step.goal;
            }
        }
        for (i, p) in parts.iter_mut().enumerate() {
            let carried = segs.iter().any(|seg| {
                seg.carrying.map(|c| c.0) == Some(i) && s >= seg.start && s <= seg.start + seg.duration
            });
            if !carried {
                *p = settled[i];
            }
        }
        (tcp, opening, parts)
    };

    // Write.
    std::fs::create_dir_all(out).map_err(|source| {
        SessionError::Io(mp_library::IoError {
            path: out.to_owned(),
            source,
        })
    })?;
    let stem = format!("{}-{seed:04}", task.name);
    let (mcap_path, result_path) = if opts.rosbag2 {
        let dir = out.join(&stem);
        std::fs::create_dir_all(&dir).map_err(|source| {
            SessionError::Io(mp_library::IoError {
                path: dir.clone(),
                source,
            })
        })?;
        (dir.join(format!("{stem}_0.mcap")), dir)
    } else {
        let p = out.join(format!("{stem}.mcap"));
        (p.clone(), p)
    };
    let mut rec = Recording::create(&mcap_path, !opts.uncompressed)?;
    let mut labels: BTreeMap<u16, String> = BTreeMap::new();
    for (i, p) in task.parts.iter().enumerate() {
        labels.insert(ids[i], p.name.to_owned());
    }
    labels.insert(gripper_id, "gripper".into());
    labels.insert(distractor_ids[0], "distractor box".into());
    labels.insert(distractor_ids[1], "distractor cube".into());
    let label_list: Vec<(u16, &str)> = labels.iter().map(|(k, v)| (*k, v.as_str())).collect();

    // Static transforms: cameras (and, under the profile, a chain to the TCP).
    // A miscalibrated rig records its cameras where it believes they are;
    // they render from where they are.
    let mut calib_rng = Rng::new(seed ^ 0xCA11_B8A7_E000_0001);
    let statics: Vec<(String, Pose)> = cameras
        .iter()
        .map(|c| {
            let recorded = match opts.defects.calib_error {
                Some((m, deg)) => defects::miscalibrate(&c.pose, m, deg, &mut calib_rng),
                None => c.pose,
            };
            (c.optical_frame(), recorded)
        })
        .collect();
    let tf_of = |parent: &str, child: &str, p: &Pose| -> (String, String, [f64; 3], [f64; 4]) {
        let q = p.rotation;
        (
            parent.to_owned(),
            child.to_owned(),
            [p.translation.x, p.translation.y, p.translation.z],
            [q.i, q.j, q.k, q.w],
        )
    };
    let write_tf =
        |rec: &mut Recording, topic: &str, stamp: Stamp, items: &[(String, String, [f64; 3], [f64; 4])]| {
            let tfs: Vec<Transform<'_>> = items
                .iter()
                .map(|(p, c, tr, r)| Transform {
                    parent: p,
                    child: c,
                    translation: *tr,
                    rotation: *r,
                })
                .collect();
            if opts.foxglove {
                return rec.write_encoded(
                    topic,
                    ("foxglove.FrameTransforms", "protobuf", foxglove::schema_data()),
                    "protobuf",
                    stamp,
                    &foxglove::frame_transforms(stamp, items),
                );
            }
            rec.write(
                topic,
                "tf2_msgs/msg/TFMessage",
                stamp,
                &ros::tf_message(stamp, &tfs),
            )
        };
    let stamp0 = Stamp(1_700_000_000_000_000_000 + seed * 1_000_000_000);
    let at = |s: f64| Stamp(stamp0.0 + (s * 1e9).round() as u64);
    let static_items: Vec<_> = statics.iter().map(|(f, p)| tf_of(&naming.world, f, p)).collect();
    write_tf(&mut rec, "/tf_static", at(0.0), &static_items)?;
    rec.write(
        &naming.topic("/task"),
        "std_msgs/msg/String",
        at(0.0),
        &ros::string(task.name),
    )?;

    // Events in time order: states at state_hz, labels at 1 Hz, keyframes,
    // camera frames at camera_hz (each camera a few ms after the last).
    #[derive(Clone)]
    enum Ev {
        State,
        Labels,
        Keyframe(String),
        Camera(usize),
    }
    let mut events: Vec<(u64, Ev)> = Vec::new();
    let n_state = (duration * opts.state_hz).floor() as usize;
    for k in 0..=n_state {
        events.push((at(k as f64 / opts.state_hz).0, Ev::State));
    }
    for k in 0..=(duration.floor() as usize) {
        events.push((at(k as f64 + 0.001).0, Ev::Labels));
    }
    if opts.keyframes {
        for st in &step_truth {
            for (name, kf) in &st.keyframes {
                events.push((at(kf.time).0, Ev::Keyframe(name.clone())));
            }
        }
    }
    let n_cam = (duration * opts.camera_hz).floor() as usize;
    for k in 0..=n_cam {
        for c in 0..cameras.len() {
            events.push((
                at(k as f64 / opts.camera_hz + 0.004 + 0.007 * c as f64).0,
                Ev::Camera(c),
            ));
        }
    }
    events.sort_by_key(|e| e.0);
    let joint_names = ["left_finger_joint", "right_finger_joint"];
    let mut frame_index = 0u64;
    for (ns, ev) in events {
        let stamp = Stamp(ns);
        let s = (ns - stamp0.0) as f64 * 1e-9;
        match ev {
            Ev::State => {
                let (tcp, opening, _) = state(s);
                let items = if opts.profile {
                    vec![
                        tf_of(&naming.world, "base_link", &t(0.0, 0.0, 0.0)),
                        tf_of("flange", &naming.tcp, &t(0.0, 0.0, 0.0)),
                        tf_of("base_link", "flange", &tcp),
                    ]
                } else {
                    vec![tf_of(&naming.world, &naming.tcp, &tcp)]
                };
                write_tf(&mut rec, "/tf", stamp, &items)?;
                if opts.foxglove {
                    rec.write_encoded(
                        &naming.topic("/gripper"),
                        (
                            "matchpolicy.GripperOpening",
                            "jsonschema",
                            foxglove::GRIPPER_JSON_SCHEMA.as_bytes(),
                        ),
                        "json",
                        stamp,
                        &foxglove::gripper_json(stamp, opening),
                    )?;
                } else {
                    let js = ros::joint_state(stamp, &joint_names, &[opening / 2.0, opening / 2.0]);
                    rec.write(
                        &naming.topic("/joint_states"),
                        "sensor_msgs/msg/JointState",
                        stamp,
                        &js,
                    )?;
                }
            }
            Ev::Labels => {
                rec.write(
                    &naming.topic("/labels"),
                    "vision_msgs/msg/LabelInfo",
                    stamp,
                    &ros::label_info(stamp, &label_list),
                )?;
            }
            Ev::Keyframe(name) => {
                rec.write(
                    &naming.topic("/keyframes"),
                    "std_msgs/msg/String",
                    stamp,
                    &ros::string(&name),
                )?;
            }
            Ev::Camera(c) => {
                let (tcp, opening, parts) = state(s);
                let gripper = gripper_mesh(opening);
                let mut inst: Vec<Instance<'_>> = Vec::new();
                for (i, p) in task.parts.iter().enumerate() {
                    inst.push(Instance {
                        mesh: &p.mesh,
                        pose: parts[i],
                        id: ids[i],
                    });
                }
                for (k, (m, p)) in distractors.iter().enumerate() {
                    inst.push(Instance {
                        mesh: m,
                        pose: *p,
                        id: distractor_ids[k],
                    });
                }
                inst.push(Instance {
                    mesh: &gripper,
                    pose: tcp,
                    id: gripper_id,
                });
                let scene = SceneMesh::with_floor(&inst, Floor::table());
                let cam = &cameras[c];
                let mut frng = Rng::new(seed ^ (frame_index.wrapping_mul(0x9E37_79B9) + 17));
                frame_index += 1;
                let mut frame = scene.render_with(
                    cam,
                    if opts.noise { Some(&mut frng) } else { None },
                    opts.defects.flying_pixels,
                );
                if opts.defects.mask_bleed > 0.0 {
                    let mut brng = Rng::new(frng.next_u64() ^ 0xB1EE_D000);
                    frame.mask = defects::bleed_mask(
                        &frame.mask,
                        cam.width as usize,
                        cam.height as usize,
                        opts.defects.mask_bleed,
                        &mut brng,
                    );
                }
                write_frame(&mut rec, &naming, cam, stamp, &frame, opts)?;
            }
        }
    }
    rec.finish(opts.rosbag2)?;

    let truth = Truth {
        task: task.name.into(),
        description: task.description.into(),
        seed,
        recording: result_path
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default(),
        world_frame: naming.world.clone(),
        gripper_frame: naming.tcp.clone(),
        symmetry: task.symmetry,
        tolerance_translation_m: task.tolerance.0,
        tolerance_rotation_deg: task.tolerance.1,
        labels,
        initial_poses_world: task
            .parts
            .iter()
            .enumerate()
            .map(|(i, p)| (p.name.to_owned(), rows(&poses[i])))
            .collect(),
        steps: step_truth,
        cameras: cameras
            .iter()
            .map(|c| CameraTruth {
                name: c.name.clone(),
                width: c.width,
                height: c.height,
                k: c.k(),
                pose_world: rows(&c.pose),
            })
            .collect(),
    };
    let sidecar = out.join(format!("{stem}.json"));
    let text = serde_json::to_string_pretty(&truth).map_err(|e| SessionError::Option(e.to_string()))?;
    std::fs::write(&sidecar, text).map_err(|source| {
        SessionError::Io(mp_library::IoError {
            path: sidecar.clone(),
            source,
        })
    })?;
    if opts.profile || opts.foxglove {
        let p = out.join(format!("{stem}.profile.toml"));
        let mut text = if opts.profile {
            profile_toml(&naming, &cameras, opts.compressed)
        } else {
            String::from("# Session profile for this recording (see recording-conventions.md)\n")
        };
        if opts.foxglove {
            // Foxglove has no joint-state schema: the profile names the
            // opening's topic and field (top-level keys, before any table).
            let keys = format!(
                "gripper_topic = \"{}\"\ngripper_field = \"opening\"\n",
                naming.topic("/gripper")
            );
            let at = text.find("\n[").map_or(text.len(), |i| i + 1);
            text.insert_str(at, &keys);
        }
        std::fs::write(&p, text).map_err(|source| {
            SessionError::Io(mp_library::IoError {
                path: p.clone(),
                source,
            })
        })?;
    }
    Ok(result_path)
}

/// The parts' poses at the start of step `si` (earlier steps' objects at
/// their goals).
fn parts_at_step(task: &Task, initial: &[Pose], si: usize) -> Vec<Pose> {
    let mut p = initial.to_vec();
    for step in &task.steps[..si] {
        let oi = task.parts.iter().position(|q| q.name == step.object).unwrap_or(0);
        let pi = task
            .parts
            .iter()
            .position(|q| q.name == step.placement)
            .unwrap_or(0);
        p[oi] = p[pi] * step.goal;
    }
    p
}

/// TCP pose when the hinged object of step `si` has turned share `s` of the
/// way from its start to its goal.
fn hinge_tcp(task: &Task, si: usize, parts: &[Pose], s: f64) -> Pose {
    let step = &task.steps[si];
    let oi = task.parts.iter().position(|q| q.name == step.object).unwrap_or(0);
    let pi = task
        .parts
        .iter()
        .position(|q| q.name == step.placement)
        .unwrap_or(0);
    let start = parts[pi].inverse() * parts[oi];
    let goal = step.goal;
    let (origin, axis) = step.hinge.unwrap_or(([0.0; 3], [0.0, 0.0, 1.0]));
    let delta = start.inverse() * goal;
    let angle = delta.rotation.angle()
        * delta
            .rotation
            .axis()
            .map_or(1.0, |a| a.dot(&Vector3::from(axis)).signum());
    let turn = Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), angle * s),
    );
    let o = t(origin[0], origin[1], origin[2]);
    parts[pi] * start * o * turn * o.inverse() * step.grasp
}

/// One image on `topic` in the session's envelope: ROS 2 or Foxglove,
/// raw (`encoding`, `step`) or compressed (`format`).
enum Pixels<'a> {
    Raw {
        encoding: &'a str,
        step: u32,
        data: &'a [u8],
    },
    Compressed {
        format: &'a str,
        data: Vec<u8>,
    },
}

fn write_image(
    rec: &mut Recording,
    topic: &str,
    stamp: Stamp,
    frame_id: &str,
    (w, h): (u32, u32),
    px: Pixels<'_>,
    opts: &Options,
) -> Result<(), SessionError> {
    let schema = foxglove::schema_data();
    match (px, opts.foxglove) {
        (Pixels::Raw { encoding, step, data }, false) => rec.write(
            topic,
            "sensor_msgs/msg/Image",
            stamp,
            &ros::image(stamp, frame_id, w, h, encoding, step, data),
        )?,
        (Pixels::Compressed { format, data }, false) => rec.write(
            topic,
            "sensor_msgs/msg/CompressedImage",
            stamp,
            &ros::compressed_image(stamp, frame_id, format, &data),
        )?,
        (Pixels::Raw { encoding, step, data }, true) => rec.write_encoded(
            topic,
            ("foxglove.RawImage", "protobuf", schema),
            "protobuf",
            stamp,
            &foxglove::raw_image(stamp, frame_id, w, h, encoding, step, data),
        )?,
        (Pixels::Compressed { format, data }, true) => rec.write_encoded(
            topic,
            ("foxglove.CompressedImage", "protobuf", schema),
            "protobuf",
            stamp,
            &foxglove::compressed_image(stamp, frame_id, format, &data),
        )?,
    }
    Ok(())
}

fn write_frame(
    rec: &mut Recording,
    naming: &Naming,
    cam: &Camera,
    stamp: Stamp,
    f: &Frame,
    opts: &Options,
) -> Result<(), SessionError> {
    let (w, h) = (cam.width, cam.height);
    let frame_id = cam.optical_frame();
    let bgr = opts.color_encoding == "bgr8";
    let topic = |what: &str| naming.image_topic(&cam.name, what, opts.compressed);
    let mut color = Vec::with_capacity(f.color.len() * 3);
    for c in &f.color {
        if bgr && !opts.compressed {
            color.extend_from_slice(&[c[2], c[1], c[0]]);
        } else {
            color.extend_from_slice(c);
        }
    }
    let enc = if bgr { "bgr8" } else { "rgb8" };
    let px = if opts.compressed {
        // image_transport's format string: source encoding, codec, and
        // the encoding the codec was fed (OpenCV's bgr8).
        Pixels::Compressed {
            format: if bgr {
                "bgr8; jpeg compressed bgr8"
            } else {
                "rgb8; jpeg compressed bgr8"
            },
            data: compressed::jpeg(&color, w, h, 90),
        }
    } else {
        Pixels::Raw {
            encoding: enc,
            step: w * 3,
            data: &color,
        }
    };
    write_image(rec, &topic("color"), stamp, &frame_id, (w, h), px, opts)?;
    let float = opts.depth_encoding == "32FC1";
    let mm: Vec<u16> = f
        .depth
        .iter()
        .map(|z| (z * 1000.0).round().clamp(0.0, 65535.0) as u16)
        .collect();
    let raw_depth: Vec<u8> = if float {
        f.depth
            .iter()
            .flat_map(|z| (if *z > 0.0 { *z } else { f32::NAN }).to_le_bytes())
            .collect()
    } else {
        mm.iter().flat_map(|d| d.to_le_bytes()).collect()
    };
    let px = match (opts.compressed, float) {
        (false, _) => Pixels::Raw {
            encoding: if float { "32FC1" } else { "16UC1" },
            step: if float { w * 4 } else { w * 2 },
            data: &raw_depth,
        },
        (true, false) => Pixels::Compressed {
            format: "16UC1; compressedDepth png",
            data: compressed::compressed_depth_16(&mm, w, h),
        },
        (true, true) => Pixels::Compressed {
            format: "32FC1; compressedDepth png",
            data: compressed::compressed_depth_32(&f.depth, w, h),
        },
    };
    write_image(rec, &topic("depth"), stamp, &frame_id, (w, h), px, opts)?;
    let info = naming.camera(&cam.name, "info");
    if opts.foxglove {
        rec.write_encoded(
            &info,
            ("foxglove.CameraCalibration", "protobuf", foxglove::schema_data()),
            "protobuf",
            stamp,
            &foxglove::calibration(stamp, &frame_id, w, h, &cam.k()),
        )?;
    } else {
        rec.write(
            &info,
            "sensor_msgs/msg/CameraInfo",
            stamp,
            &ros::camera_info(stamp, &frame_id, w, h, &cam.k()),
        )?;
    }
    let m16: &[u16] = &f.mask;
    let m8: Vec<u8> = f.mask.iter().map(|v| (*v).min(255) as u8).collect();
    let raw_mask: Vec<u8> = if opts.mask16 {
        m16.iter().flat_map(|v| v.to_le_bytes()).collect()
    } else {
        m8.clone()
    };
    let px = match (opts.compressed, opts.mask16) {
        (false, sixteen) => Pixels::Raw {
            encoding: if sixteen { "mono16" } else { "mono8" },
            step: if sixteen { w * 2 } else { w },
            data: &raw_mask,
        },
        (true, true) => Pixels::Compressed {
            format: "mono16; png compressed mono16",
            data: compressed::png16(m16, w, h),
        },
        (true, false) => Pixels::Compressed {
            format: "mono8; png compressed mono8",
            data: compressed::png8(&m8, w, h),
        },
    };
    write_image(rec, &topic("mask"), stamp, &frame_id, (w, h), px, opts)?;
    Ok(())
}

fn profile_toml(naming: &Naming, cameras: &[Camera], compressed: bool) -> String {
    let mut s = String::from("# Session profile for this recording (see recording-conventions.md)\n");
    s += &format!(
        "world_frame = \"{}\"\ngripper_frame = \"{}\"\n",
        naming.world, naming.tcp
    );
    s += "gripper_joints = [\"left_finger_joint\", \"right_finger_joint\"]\n";
    s += &format!(
        "joint_states_topic = \"{}\"\nlabels_topic = \"{}\"\nkeyframes_topic = \"{}\"\ntask_topic = \"{}\"\n",
        naming.topic("/joint_states"),
        naming.topic("/labels"),
        naming.topic("/keyframes"),
        naming.topic("/task")
    );
    for c in cameras {
        s += &format!(
            "\n[cameras.{n}]\ncolor = \"{}\"\ndepth = \"{}\"\ninfo = \"{}\"\nmask = \"{}\"\n",
            naming.image_topic(&c.name, "color", compressed),
            naming.image_topic(&c.name, "depth", compressed),
            naming.image_topic(&c.name, "info", compressed),
            naming.image_topic(&c.name, "mask", compressed),
            n = c.name
        );
    }
    s
}

/// Frames per second of rendering `task`'s parts on the table (scene
/// built once per frame, as a recording does), cycling over 3 cameras.
pub fn render_benchmark(task: &Task, frames: usize, width: u32, height: u32) -> f64 {
    let gripper = gripper_mesh(OPEN);
    let mut inst = Vec::new();
    for (i, p) in task.parts.iter().enumerate() {
        inst.push(Instance {
            mesh: &p.mesh,
            pose: t(-0.1 + 0.2 * i as f64, 0.05 * i as f64, 0.0),
            id: 1 + i as u16,
        });
    }
    inst.push(Instance {
        mesh: &gripper,
        pose: t(0.0, 0.0, 0.3),
        id: 100,
    });
    let cams: Vec<Camera> = (0..3)
        .map(|k| {
            let az = 2.0 * std::f64::consts::PI * k as f64 / 3.0;
            Camera::look_at(
                "c",
                [0.78 * az.cos(), 0.78 * az.sin(), 0.55],
                [0.0, 0.0, 0.05],
                width,
                height,
                58.0,
            )
        })
        .collect();
    let mut rng = Rng::new(1);
    let started = std::time::Instant::now();
    let mut checksum = 0u64;
    for f in 0..frames {
        let scene = SceneMesh::with_floor(&inst, Floor::table());
        let frame = scene.render(&cams[f % 3], Some(&mut rng));
        checksum = checksum.wrapping_add(frame.mask.iter().map(|&m| m as u64).sum::<u64>());
    }
    std::hint::black_box(checksum);
    frames as f64 / started.elapsed().as_secs_f64()
}
