//! `mp-datasets`: synthetic data for matchpolicy.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(version, about = "Synthetic data for matchpolicy's tests and benchmarks")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the tasks (and the registration benchmark's shapes).
    List,
    /// Simulate scripted demonstrations of a task and record each episode
    /// as a ROS 2 MCAP file (plain sensor_msgs, tf2_msgs, vision_msgs,
    /// std_msgs), with a ground-truth JSON sidecar beside it.
    ///
    /// Example: mp-datasets generate --task plug-charger --episodes 10 --seed 0 --out demos
    Generate {
        /// Task name (see `mp-datasets list`).
        #[arg(long)]
        task: String,
        #[arg(long, default_value_t = 1)]
        episodes: u64,
        /// Seed of the first episode; episode k uses seed + k.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory (created).
        #[arg(long)]
        out: PathBuf,
        /// RGB-D cameras around the table: a count, 1 to 4 (front, left,
        /// right, back), or names of the three-camera rig's cameras to keep
        /// (e.g. `front` or `front,left`: the scene is the full rig's, only
        /// the other cameras are not recorded).
        #[arg(long, default_value = "3", value_parser = parse_cameras)]
        cameras: Cameras,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        /// Color encoding: rgb8 or bgr8.
        #[arg(long, default_value = "rgb8", value_parser = ["rgb8", "bgr8"])]
        color: String,
        /// Depth encoding: 16UC1 (millimetres) or 32FC1 (metres).
        #[arg(long, default_value = "16UC1", value_parser = ["16UC1", "32FC1"])]
        depth: String,
        /// 16-bit instance masks (mono16) instead of mono8.
        #[arg(long)]
        mask16: bool,
        /// No instance masks and no /labels: colour, depth, CameraInfo, TF
        /// and joint states only, as a robot's own bag records (the sidecar
        /// keeps the labels). mp-ingest and mp-infer segment them from
        /// geometry and colour (`--segment auto` picks that by itself).
        /// With `--profile`, the profile names no mask and no labels topic.
        #[arg(long)]
        no_masks: bool,
        /// Label the first distractor with the first step's object's name,
        /// as a segmenter that labels by class does (two "mug"s): mp-infer
        /// then tells the object by its look, as without masks.
        #[arg(long, conflicts_with = "no_masks")]
        class_labels: bool,
        /// Depth from its own camera 15 mm beside the colour one, on
        /// <cam>/depth/image_rect_raw with <cam>/depth/camera_info, as
        /// realsense-ros records without align_depth.enable:=true (with
        /// --stereo-depth, that camera's own matcher; with --compressed, on
        /// .../compressedDepth); mp-ingest registers it to the colour.
        #[arg(long, conflicts_with_all = ["profile", "foxglove"])]
        unaligned_depth: bool,
        /// Publish /keyframes annotations (pick, preplace, place).
        #[arg(long)]
        keyframes: bool,
        /// Non-default topics and frames, with a session profile (.profile.toml) beside each file.
        #[arg(long)]
        profile: bool,
        /// Write each episode as a rosbag2 directory (metadata.yaml + .mcap).
        #[arg(long)]
        rosbag2: bool,
        /// Noise-free depth (ground truth for surface tests).
        #[arg(long)]
        no_noise: bool,
        /// Extra seconds with the robot at home before the first step:
        /// long sessions for throughput benchmarks (4 cameras at 640x480
        /// with --hold 300 make about 2 GB).
        #[arg(long, default_value_t = 0.0)]
        hold: f64,
        /// Uncompressed MCAP chunks (as `ros2 bag record` writes without a
        /// compression preset) instead of zstd.
        #[arg(long)]
        uncompressed: bool,
        /// Record each camera's extrinsics (/tf_static) off by MM millimetres
        /// and DEG degrees in random directions, as a real rig's calibration
        /// is. The sidecar keeps the true poses. Example: --calib-error 2,0.3
        #[arg(long, value_name = "MM,DEG", value_parser = mp_datasets::defects::Defects::parse_calib)]
        calib_error: Option<(f64, f64)>,
        /// Spill instance labels up to PX pixels onto the background and onto
        /// neighbouring objects, as learned segmenters do at edges.
        #[arg(long, value_name = "PX", default_value_t = 0.0)]
        mask_bleed: f64,
        /// Depth at silhouettes mixes the two surfaces (points floating in
        /// the gap) instead of mostly dropping out.
        #[arg(long)]
        flying_pixels: bool,
        /// Depth as an active stereo camera (RealSense D455: 95 mm baseline,
        /// 0.11 px disparity error) records it, in place of the
        /// time-of-flight noise model: noise correlated over a 5 px matching
        /// window (σ_z = z²·σ_d/(f·B)), the nearer surface spread 1-2 px over
        /// the farther at depth edges and the pixels whose window straddles
        /// an edge given a depth between the two surfaces, structures under 4 px wide given the
        /// background's depth, and holes (occlusion bands beside near objects,
        /// texture-less patches on 3 % of the image that persist between
        /// frames). Combines with --calib-error, --mask-bleed and --cameras.
        #[arg(long)]
        stereo_depth: bool,
        /// Draw each part up to this share bigger or smaller per episode
        /// (uniform in 1 ± F, at most 0.3), the expert's grasp and goal
        /// scaled with it, as the copies of one object differ between
        /// recordings (a lab's mugs, a batch of pegs and fixtures). The
        /// scene is otherwise the one the seed draws without it.
        #[arg(long, value_name = "F", default_value_t = 0.0)]
        size_jitter: f64,
        /// Record each camera with its own exposure and white balance, drawn
        /// per episode: up to F off in exposure (gain e^±F) and F/3 per
        /// channel, bright surfaces clipped, as auto exposure and white
        /// balance settle on a real rig (at most 1). Example: --lighting 0.3
        #[arg(long, value_name = "F", default_value_t = 0.0)]
        lighting: f64,
        /// Light each episode's scene anew: one exposure for all its cameras,
        /// drawn per episode up to F off (gain e^±F, bright surfaces clipped),
        /// as a room lit differently on the day of the demos and of a test.
        /// Combines with --lighting (at most 1). Example: --scene-exposure 0.6
        #[arg(long, value_name = "F", default_value_t = 0.0)]
        scene_exposure: f64,
        /// Record image_transport's compressed topics instead of raw images:
        /// jpeg colour at quality 90 on <cam>/color/image_raw/compressed,
        /// png masks on <cam>/mask/compressed, and compressed_depth's png
        /// on <cam>/aligned_depth_to_color/image_raw/compressedDepth.
        #[arg(long)]
        compressed: bool,
        /// Record images, calibrations and transforms with Foxglove's
        /// protobuf schemas, and the gripper opening as JSON on /gripper
        /// (the profile written beside the recording names it; mp-ingest and
        /// mp-infer find it there). Combines with --compressed.
        #[arg(long)]
        foxglove: bool,
    },
    /// Measure rendering speed: camera frames (color, depth, mask) per
    /// second for a task's first scene, without writing anything.
    RenderBench {
        #[arg(long, default_value = "phone-on-base")]
        task: String,
        #[arg(long, default_value_t = 300)]
        frames: usize,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
    },
    /// Write the registration benchmark set: PLY pairs (full model as
    /// target, a noisy partial view moved by a random pose as source) and a
    /// pairs.json manifest with the true source→target transforms.
    /// Judge predictions (mp-infer --out .parquet or --csv .csv) against
    /// the ground-truth sidecars beside the recordings they name,
    /// symmetry-aware: a roll turned about its own axis is still right. A
    /// keyframe without a predicted pose is a failure.
    ///
    /// Example: mp-datasets score predictions.parquet
    Score {
        predictions: PathBuf,
        /// Success tolerance, metres.
        #[arg(long, default_value_t = 0.01)]
        tol_translation: f64,
        /// Success tolerance, degrees.
        #[arg(long, default_value_t = 10.0)]
        tol_rotation: f64,
        /// Judge each task at its own tolerance, set by its clearance
        /// (docs/benchmarks.md lists them: the charger's 2 mm / 5°, the
        /// peg's 1.5 mm / 5°, ...), instead of --tol-translation and
        /// --tol-rotation for all.
        #[arg(long, conflicts_with_all = ["tol_translation", "tol_rotation"])]
        per_task: bool,
        /// Print one JSON object per scored keyframe instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Pack colour and depth image files into a one-camera ROS 2 MCAP
    /// session, so that captures made without a robot (TUM, Redwood, your
    /// own) can be segmented and inspected:
    /// `mp-ingest --inspect --segment geometric OUT`. Without --pose the
    /// camera is placed so that the dominant plane in the first frame (the
    /// table, the floor) is level at z = 0.
    ///
    /// Example: mp-datasets pack-frames --intrinsics intrinsics.json
    /// --color 'rgb/*.png' --depth 'depth/*.png' --out capture.mcap
    PackFrames {
        /// JSON with fx, fy, cx, cy and depth_scale (metres per depth
        /// unit, default 0.001).
        #[arg(long)]
        intrinsics: PathBuf,
        /// Colour images (files or glob patterns), paired with --depth in
        /// sorted order.
        #[arg(long, num_args = 1.., required = true)]
        color: Vec<PathBuf>,
        /// 16-bit grey depth images, one per colour image.
        #[arg(long, num_args = 1.., required = true)]
        depth: Vec<PathBuf>,
        /// The camera's optical frame in the world: x,y,z,qx,qy,qz,qw.
        #[arg(long, value_delimiter = ',', num_args = 7, allow_negative_numbers = true)]
        pose: Option<Vec<f64>>,
        /// Frames per second the images are stamped at.
        #[arg(long, default_value_t = 5.0)]
        fps: f64,
        /// Task name, written on /task.
        #[arg(long)]
        task: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
    RegistrationPairs {
        /// Output directory (created).
        #[arg(long)]
        out: PathBuf,
        /// Pairs per shape.
        #[arg(long, default_value_t = 10)]
        per_shape: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Gaussian noise on the source, metres.
        #[arg(long, default_value_t = 0.001)]
        noise: f64,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::List => {
            println!("tasks:");
            for name in mp_datasets::tasks::task_names() {
                let t = mp_datasets::tasks::task(name).context("task list out of sync")?;
                println!(
                    "  {name:14} {} ({} step{})",
                    t.description,
                    t.steps.len(),
                    if t.steps.len() > 1 { "s" } else { "" }
                );
            }
            println!("registration benchmark shapes:");
            for s in mp_datasets::shape_names() {
                let m = mp_datasets::shape(s).context("shape list out of sync")?;
                println!("  {s:10} {:6.1} cm² of surface", m.area() * 1e4);
            }
        }
        Command::Generate {
            task,
            episodes,
            seed,
            out,
            cameras,
            width,
            height,
            color,
            depth,
            mask16,
            no_masks,
            class_labels,
            unaligned_depth,
            keyframes,
            profile,
            rosbag2,
            no_noise,
            hold,
            uncompressed,
            calib_error,
            mask_bleed,
            flying_pixels,
            stereo_depth,
            size_jitter,
            lighting,
            scene_exposure,
            compressed,
            foxglove,
        } => {
            if !(0.0..=10.0).contains(&mask_bleed) {
                anyhow::bail!("--mask-bleed must be 0 to 10 pixels, got {mask_bleed}");
            }
            if !(0.0..=1.0).contains(&lighting) {
                anyhow::bail!("--lighting must be 0 to 1, got {lighting}");
            }
            if !(0.0..=1.0).contains(&scene_exposure) {
                anyhow::bail!("--scene-exposure must be 0 to 1, got {scene_exposure}");
            }
            let t = mp_datasets::tasks::task(&task).ok_or_else(|| {
                anyhow::anyhow!("unknown task '{task}'; `mp-datasets list` shows the tasks")
            })?;
            let (cameras, only_cameras) = match cameras {
                Cameras::Count(n) => (n, None),
                Cameras::Named(names) => (3, Some(names)),
            };
            let opts = mp_datasets::session::Options {
                cameras,
                only_cameras,
                width,
                height,
                color_encoding: color,
                depth_encoding: depth,
                mask16,
                no_masks,
                keyframes,
                profile,
                rosbag2,
                noise: !no_noise,
                hold,
                uncompressed,
                defects: mp_datasets::defects::Defects {
                    calib_error,
                    mask_bleed,
                    flying_pixels,
                    stereo: stereo_depth.then(mp_datasets::stereo::Stereo::default),
                    lighting,
                    scene_exposure,
                },
                size_jitter,
                compressed,
                foxglove,
                class_labels,
                unaligned_depth,
                ..Default::default()
            };
            let started = std::time::Instant::now();
            for k in 0..episodes {
                let path = mp_datasets::session::generate(&t, seed.wrapping_add(k), &opts, &out)?;
                eprintln!("[{}/{episodes}] {}", k + 1, path.display());
            }
            eprintln!(
                "{episodes} episode(s) of {task} in {:.1} s",
                started.elapsed().as_secs_f64()
            );
        }
        Command::PackFrames {
            intrinsics,
            color,
            depth,
            pose,
            fps,
            task,
            out,
        } => {
            use mp_datasets::frames;
            if !(fps.is_finite() && fps > 0.0) {
                anyhow::bail!("--fps must be a positive number of frames per second, got {fps}");
            }
            let k = frames::Intrinsics::read(&intrinsics)?;
            let (color, depth) = (
                mp_ingest::session::expand_inputs(&color),
                mp_ingest::session::expand_inputs(&depth),
            );
            if color.len() != depth.len() {
                anyhow::bail!("{} colour images but {} depth images", color.len(), depth.len());
            }
            let packed: Vec<frames::Frame> = color
                .iter()
                .zip(&depth)
                .map(|(c, d)| frames::read_frame(c, d, k.depth_scale))
                .collect::<Result<_, _>>()?;
            let first = packed.first().context("no images given")?;
            let pose = match pose {
                Some(v) => {
                    let q = nalgebra::Quaternion::new(v[6], v[3], v[4], v[5]);
                    if !v.iter().all(|x| x.is_finite()) || q.norm() < 1e-9 {
                        anyhow::bail!("--pose must be x,y,z,qx,qy,qz,qw with a non-zero quaternion");
                    }
                    mp_library::Pose::from_parts(
                        nalgebra::Translation3::new(v[0], v[1], v[2]),
                        nalgebra::UnitQuaternion::from_quaternion(q),
                    )
                }
                None => {
                    let pts: Vec<nalgebra::Point3<f64>> = frames::points(first, &k, 4)
                        .into_iter()
                        .map(|p| nalgebra::Point3::new(p[0], p[1], p[2]))
                        .collect();
                    mp_ingest::segment::levelling_pose(&pts)
                        .with_context(|| format!("levelling the camera over {}", color[0].display()))?
                }
            };
            frames::pack(&packed, &k, &pose, fps, task.as_deref(), &out)?;
            let down = (-(pose.rotation * nalgebra::Vector3::z()).z)
                .clamp(-1.0, 1.0)
                .asin()
                .to_degrees();
            println!(
                "{} frame(s) of {}x{} -> {}; camera {:.2} m above the plane, looking {:.0}° below the horizon",
                packed.len(),
                first.width,
                first.height,
                out.display(),
                pose.translation.vector.z,
                down
            );
        }
        Command::RenderBench {
            task,
            frames,
            width,
            height,
        } => {
            let t = mp_datasets::tasks::task(&task).ok_or_else(|| {
                anyhow::anyhow!("unknown task '{task}'; `mp-datasets list` shows the tasks")
            })?;
            let fps = mp_datasets::session::render_benchmark(&t, frames, width, height);
            println!(
                "{frames} frames of {width}x{height} (color, depth with noise, mask) at {fps:.1} frames/s on {} threads",
                rayon::current_num_threads()
            );
        }
        Command::Score {
            predictions,
            tol_translation,
            tol_rotation,
            per_task,
            json,
        } => {
            let preds = mp_datasets::score::read_predictions(&predictions)
                .with_context(|| format!("reading {}", predictions.display()))?;
            let tolerance = (!per_task).then_some((tol_translation, tol_rotation));
            let scored = mp_datasets::score::score(&preds, tolerance)?;
            if json {
                for s in &scored {
                    println!(
                        "{}",
                        serde_json::json!({
                            "episode": s.episode, "task": s.task, "step": s.step, "phase": s.phase,
                            "translation_m": s.error.map(|e| e.0), "rotation_deg": s.error.map(|e| e.1),
                            "success": s.success,
                        })
                    );
                }
                return Ok(());
            }
            // (task, phase) → successes, count, summed errors, count with a pose.
            type Tally = (usize, usize, f64, f64, usize);
            let mut table: std::collections::BTreeMap<(String, String), Tally> = Default::default();
            for s in &scored {
                let e = table.entry((s.task.clone(), s.phase.clone())).or_default();
                e.0 += s.success as usize;
                e.1 += 1;
                if let Some((t, r)) = s.error {
                    e.2 += t;
                    e.3 += r;
                    e.4 += 1;
                }
            }
            match tolerance {
                Some((t, r)) => println!("symmetry-aware success at {} cm / {r}°:", t * 100.0),
                None => println!("symmetry-aware success at each task's tolerance:"),
            }
            println!(
                "{:16} {:9} {:>9} {:>9} {:>8}",
                "task", "phase", "success", "mean mm", "mean °"
            );
            for ((task, phase), (ok, n, t, r, m)) in &table {
                let m = (*m).max(1) as f64;
                println!(
                    "{task:16} {phase:9} {ok:>4}/{n:<4} {:>9.1} {:>8.1}",
                    t / m * 1e3,
                    r / m
                );
            }
            let ok = scored.iter().filter(|s| s.success).count();
            println!("all: {ok}/{} keyframes", scored.len());
        }
        Command::RegistrationPairs {
            out,
            per_shape,
            seed,
            noise,
        } => {
            let pairs = mp_datasets::pairs::benchmark_pairs(per_shape, seed, noise);
            mp_datasets::pairs::write_pairs(&out, &pairs)
                .with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {} pairs to {}", pairs.len(), out.display());
        }
    }
    Ok(())
}

/// `--cameras`: how many, or which of the three-camera rig.
#[derive(Clone, Debug)]
enum Cameras {
    Count(usize),
    Named(Vec<String>),
}

fn parse_cameras(s: &str) -> Result<Cameras, String> {
    if let Ok(n) = s.parse::<usize>() {
        return Ok(Cameras::Count(n));
    }
    let names: Vec<String> = s.split(',').map(|n| n.trim().to_owned()).collect();
    let rig = ["front", "left", "right"];
    match names.iter().find(|n| !rig.contains(&n.as_str())) {
        Some(bad) => Err(format!(
            "'{bad}' is not a camera of the rig (front, left, right); give a count 1 to 4 or names such as front,left"
        )),
        None => Ok(Cameras::Named(names)),
    }
}
