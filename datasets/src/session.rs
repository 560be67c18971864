//! One simulated demonstration, start to finish: a randomised scene, a
//! scripted expert with a floating two-finger gripper, RGB-D cameras, and
//! everything written as a ROS 2 MCAP recording with a ground-truth sidecar.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mp_library::Pose;

use crate::defects::{self, Defects};
use crate::expert::{OPEN, Script};
use crate::recording::{Recording, RecordingError};
use crate::render::{Camera, Floor, Frame, Instance, SceneMesh};
use crate::ros::{self, Stamp, Transform};
use crate::scene::{Scene, t};
use crate::tasks::Task;
use crate::truth::Truth;
use crate::{Mesh, Rng};
use crate::{compressed, foxglove};

/// How a session is recorded; every option exercises a part of the
/// recording contract.
#[derive(Clone, Debug)]
pub struct Options {
    pub cameras: usize,
    /// Record only these of the rig's cameras (by name: front, left, right,
    /// back), the scene and the rest of the rig drawn as the full rig's,
    /// so a one-camera session shows the same episode as a three-camera
    /// one. `None`: all of them.
    pub only_cameras: Option<Vec<String>>,
    pub width: u32,
    pub height: u32,
    /// "rgb8" or "bgr8".
    pub color_encoding: String,
    /// "16UC1" (mm) or "32FC1" (m).
    pub depth_encoding: String,
    /// 8 or 16-bit instance masks.
    pub mask16: bool,
    /// No instance masks and no /labels, as a robot's own bag records
    /// (colour, depth, CameraInfo, TF and joint states only); the sidecar
    /// still holds the labels, as the ground truth.
    pub no_masks: bool,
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
    /// Each part drawn this share bigger or smaller per episode (uniform in
    /// 1 ± it, the expert's grasp and goal scaled with their part), as the
    /// copies of one object differ between a lab's recordings. 0: every
    /// episode's parts are the task's own.
    pub size_jitter: f64,
    /// image_transport's compressed topics instead of raw images: jpeg
    /// colour (quality 90), png masks, `compressedDepth png` depth.
    pub compressed: bool,
    /// Foxglove's protobuf schemas for images, calibrations and transforms,
    /// and the gripper opening as JSON on `/gripper` (named in a profile
    /// written beside the recording); labels, task and keyframes stay ROS 2.
    pub foxglove: bool,
    /// The first distractor labelled with the first step's object's name,
    /// as a segmenter that labels by class names a second mug "mug": which
    /// is the object is then told by look, not by label.
    pub class_labels: bool,
    /// Depth from its own camera 15 mm beside the colour one, on
    /// `<cam>/depth/image_rect_raw` with `<cam>/depth/camera_info`, as
    /// realsense-ros records it without `align_depth.enable` (ROS 2
    /// topics, raw or compressed, default names only; not Foxglove's or a
    /// profile's). With stereo depth, the depth camera's own matcher makes it.
    pub unaligned_depth: bool,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            cameras: 3,
            only_cameras: None,
            width: 320,
            height: 240,
            color_encoding: "rgb8".into(),
            depth_encoding: "16UC1".into(),
            mask16: false,
            no_masks: false,
            keyframes: false,
            profile: false,
            rosbag2: false,
            noise: true,
            camera_hz: 5.0,
            state_hz: 30.0,
            hold: 0.0,
            uncompressed: false,
            defects: Defects::default(),
            size_jitter: 0.0,
            compressed: false,
            foxglove: false,
            class_labels: false,
            unaligned_depth: false,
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

/// Simulates one episode of `task` and writes it under `out`; returns the
/// recording's path (a file, or the rosbag2 directory).
pub fn generate(task: &Task, seed: u64, opts: &Options, out: &Path) -> Result<PathBuf, SessionError> {
    if !(1..=4).contains(&opts.cameras) {
        return Err(SessionError::Option(format!(
            "--cameras must be 1 to 4, got {}",
            opts.cameras
        )));
    }
    if let Some(names) = &opts.only_cameras {
        let rig = &crate::scene::CAMERA_NAMES[..opts.cameras];
        if names.is_empty() || names.iter().any(|n| !rig.contains(&n.as_str())) {
            return Err(SessionError::Option(format!(
                "--cameras names must be among the rig's {} ({}), got {}",
                opts.cameras,
                rig.join(", "),
                names.join(",")
            )));
        }
    }
    if !(128..=640).contains(&opts.width) || !(128..=480).contains(&opts.height) {
        return Err(SessionError::Option(format!(
            "resolution must be 128x128 to 640x480, got {}x{}",
            opts.width, opts.height
        )));
    }
    if !(0.0..=0.3).contains(&opts.size_jitter) {
        return Err(SessionError::Option(format!(
            "--size-jitter must be 0 to 0.3, got {}",
            opts.size_jitter
        )));
    }
    // Drawn from its own stream, so that the scene is the one the same
    // seed draws without it.
    let resized;
    let task = if opts.size_jitter > 0.0 {
        resized = task.resized(opts.size_jitter, &mut Rng::new(seed ^ 0x5121_E000_0000_0001));
        &resized
    } else {
        task
    };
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
    let scene = Scene::draw(task, opts, &mut rng);
    let script = Script::plan(task, &scene.poses, opts.hold);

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
    let labels = record(task, seed, opts, &naming, &scene, &script, &mcap_path)?;

    let recording = result_path
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    let truth = Truth::of_episode(
        task,
        seed,
        recording,
        &naming,
        labels,
        &scene.poses,
        script.steps,
        &scene.cameras,
    );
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
            profile_toml(&naming, &scene.cameras, opts.compressed, opts.no_masks)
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

/// Records the episode as MCAP at `mcap_path`: static transforms and the
/// task, then states, labels, keyframes and camera frames in time order.
/// Returns the instance labels it recorded (the sidecar holds them too).
#[allow(clippy::too_many_arguments)]
fn record(
    task: &Task,
    seed: u64,
    opts: &Options,
    naming: &Naming,
    scene: &Scene,
    script: &Script,
    mcap_path: &Path,
) -> Result<BTreeMap<u16, String>, SessionError> {
    let Scene {
        poses,
        distractors,
        ids,
        gripper_id,
        distractor_ids,
        cameras,
    } = scene;
    let (gripper_id, duration) = (*gripper_id, script.duration);
    let state = |s: f64| script.state(task, poses, s);
    let mut rec = Recording::create(mcap_path, !opts.uncompressed)?;
    let mut labels: BTreeMap<u16, String> = BTreeMap::new();
    for (i, p) in task.parts.iter().enumerate() {
        labels.insert(ids[i], p.name.to_owned());
    }
    labels.insert(gripper_id, "gripper".into());
    let first_object = task.steps.first().map(|s| s.object).filter(|_| opts.class_labels);
    labels.insert(distractor_ids[0], first_object.unwrap_or("distractor box").into());
    labels.insert(distractor_ids[1], "distractor cube".into());
    let label_list: Vec<(u16, &str)> = labels.iter().map(|(k, v)| (*k, v.as_str())).collect();

    // Static transforms: cameras (and, under the profile, a chain to the TCP).
    // A miscalibrated rig records its cameras where it believes they are;
    // they render from where they are.
    let mut calib_rng = Rng::new(seed ^ 0xCA11_B8A7_E000_0001);
    // Each camera's exposure and white balance, from its own stream.
    let mut light_rng = Rng::new(seed ^ 0x0119_47E5_0000_0001);
    // The scene's exposure, common to the cameras, from a stream of its own
    // too: with it, the cameras' own gains are the ones drawn without it.
    let scene = defects::scene_gain(
        opts.defects.scene_exposure,
        &mut Rng::new(seed ^ 0x05CE_E000_0000_0001),
    );
    let gains: Vec<[f64; 3]> = cameras
        .iter()
        .map(|_| defects::camera_gains(opts.defects.lighting, &mut light_rng).map(|g| g * scene))
        .collect();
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
    // The depth cameras ride on the colour ones (as recorded, so a
    // miscalibrated rig's depth follows its colour camera's error).
    let statics: Vec<(String, Pose)> = if opts.unaligned_depth {
        let depth: Vec<(String, Pose)> = cameras
            .iter()
            .zip(&statics)
            .map(|(c, (_, recorded))| (depth_frame(c), recorded * colour_to_depth()))
            .collect();
        statics.into_iter().chain(depth).collect()
    } else {
        statics
    };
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
    // One episode's clock per seed, a second of epoch apart (seeds past
    // ten million share clocks rather than overflow).
    let stamp0 = Stamp(1_700_000_000_000_000_000 + (seed % 10_000_000) * 1_000_000_000);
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
        for st in &script.steps {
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
            Ev::Labels if opts.no_masks => {}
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
                // Stereo depth replaces the time-of-flight model (its
                // noise, dropouts and flying pixels) rather than adding to it.
                let stereo = opts.defects.stereo.as_ref();
                let tof_noise = opts.noise && stereo.is_none();
                let mut frame = scene.render_with(
                    cam,
                    if tof_noise { Some(&mut frng) } else { None },
                    opts.defects.flying_pixels,
                );
                let camera_seed = seed ^ 0x57E2_E000 ^ (c as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                // Unaligned depth is the depth camera's own, so that camera's
                // matcher makes it (below), at its resolution and focal length.
                if let Some(st) = stereo.filter(|_| !opts.unaligned_depth) {
                    let mut srng = Rng::new(frng.next_u64() ^ 0x0057_E2E0);
                    st.apply(
                        &mut frame.depth,
                        cam.width as usize,
                        cam.height as usize,
                        cam.fx,
                        camera_seed,
                        &mut srng,
                    );
                }
                if opts.defects.lighting > 0.0 || opts.defects.scene_exposure > 0.0 {
                    defects::expose(&mut frame.color, gains[c]);
                }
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
                if opts.unaligned_depth {
                    // The depth as its own camera beside the colour one
                    // sees it (the same noise model).
                    let dcam = depth_camera(cam);
                    let mut drng = Rng::new(frng.next_u64() ^ 0xDE97_0000);
                    let mut depth = scene
                        .render_with(
                            &dcam,
                            if tof_noise { Some(&mut drng) } else { None },
                            opts.defects.flying_pixels,
                        )
                        .depth;
                    if let Some(st) = stereo {
                        let mut srng = Rng::new(drng.next_u64() ^ 0x0057_E2E0);
                        st.apply(
                            &mut depth,
                            dcam.width as usize,
                            dcam.height as usize,
                            dcam.fx,
                            camera_seed,
                            &mut srng,
                        );
                    }
                    frame.depth = depth;
                }
                write_frame(&mut rec, naming, cam, stamp, &frame, opts)?;
            }
        }
    }
    rec.finish(opts.rosbag2)?;
    Ok(labels)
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

/// A depth camera's pose in its colour camera's optical frame: 15 mm to
/// the left and turned 0.3°, about a RealSense D435's.
fn colour_to_depth() -> Pose {
    Pose::from_parts(
        nalgebra::Translation3::new(-0.015, 0.0, 0.0),
        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.3f64.to_radians(), 0.0),
    )
}

/// The depth camera beside colour camera `cam`: its own pose, a wider
/// field of view at four fifths of the resolution (a D435's depth sees
/// 87° across where its colour sees 69°).
fn depth_camera(cam: &Camera) -> Camera {
    Camera::centred(
        &cam.name,
        cam.width * 4 / 5,
        cam.height * 4 / 5,
        cam.fx * 0.6,
        cam.pose * colour_to_depth(),
    )
}

fn depth_frame(cam: &Camera) -> String {
    format!("{}_depth_optical_frame", cam.name)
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
    // The depth's own row length (its camera's, where that is another).
    let dcam = opts.unaligned_depth.then(|| depth_camera(cam));
    let (dw, dh) = dcam.as_ref().map_or((w, h), |d| (d.width, d.height));
    let px = match (opts.compressed, float) {
        (false, _) => Pixels::Raw {
            encoding: if float { "32FC1" } else { "16UC1" },
            step: if float { dw * 4 } else { dw * 2 },
            data: &raw_depth,
        },
        (true, false) => Pixels::Compressed {
            format: "16UC1; compressedDepth png",
            data: compressed::compressed_depth_16(&mm, dw, dh),
        },
        (true, true) => Pixels::Compressed {
            format: "32FC1; compressedDepth png",
            data: compressed::compressed_depth_32(&f.depth, dw, dh),
        },
    };
    if let Some(d) = &dcam {
        let raw = format!("/{}/depth/image_rect_raw", cam.name);
        let topic = if opts.compressed {
            format!("{raw}/compressedDepth")
        } else {
            raw
        };
        let frame = depth_frame(cam);
        write_image(rec, &topic, stamp, &frame, (d.width, d.height), px, opts)?;
        rec.write(
            &format!("/{}/depth/camera_info", cam.name),
            "sensor_msgs/msg/CameraInfo",
            stamp,
            &ros::camera_info(stamp, &frame, d.width, d.height, &d.k()),
        )?;
    } else {
        write_image(rec, &topic("depth"), stamp, &frame_id, (w, h), px, opts)?;
    }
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
    if opts.no_masks {
        return Ok(());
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

/// The recording's own profile; without masks it names no mask topic and
/// no labels topic, as a RealSense rig's profile would.
fn profile_toml(naming: &Naming, cameras: &[Camera], compressed: bool, no_masks: bool) -> String {
    let mut s = String::from("# Session profile for this recording (see recording-conventions.md)\n");
    s += &format!(
        "world_frame = \"{}\"\ngripper_frame = \"{}\"\n",
        naming.world, naming.tcp
    );
    s += "gripper_joints = [\"left_finger_joint\", \"right_finger_joint\"]\n";
    s += &format!("joint_states_topic = \"{}\"\n", naming.topic("/joint_states"));
    if !no_masks {
        s += &format!("labels_topic = \"{}\"\n", naming.topic("/labels"));
    }
    s += &format!(
        "keyframes_topic = \"{}\"\ntask_topic = \"{}\"\n",
        naming.topic("/keyframes"),
        naming.topic("/task")
    );
    for c in cameras {
        s += &format!(
            "\n[cameras.{n}]\ncolor = \"{}\"\ndepth = \"{}\"\ninfo = \"{}\"\n",
            naming.image_topic(&c.name, "color", compressed),
            naming.image_topic(&c.name, "depth", compressed),
            naming.image_topic(&c.name, "info", compressed),
            n = c.name
        );
        if !no_masks {
            s += &format!("mask = \"{}\"\n", naming.image_topic(&c.name, "mask", compressed));
        }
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
