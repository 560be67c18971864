//! `mp-ingest`: robot sessions (MCAP / rosbag2) into the demo library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use mp_ingest::batch::{Batch, Outcome};
use mp_ingest::{Profile, Session, keyframes};

/// Reads robot sessions recorded as plain ROS 2 (a `ros2 bag record` MCAP
/// file or sqlite3 `.db3` file, or its rosbag2 directory) and derives the demonstration: cameras,
/// TF, labels and the pick / preplace / place keyframes of each step.
///
/// Each step's object and placement are segmented from the instance masks,
/// fused over cameras into world-frame clouds (4 mm voxels, with colors),
/// and stored as demo samples (pick, preplace, place) in the Parquet demo
/// library, partitioned by task. Ingesting the same recording twice adds
/// nothing (content hash) unless --force.
///
/// Examples:
///   mp-ingest session.mcap
///   mp-ingest --library demos/ --profile robot.toml bags/run_*/
///   mp-ingest --inspect session.mcap
#[derive(Parser)]
#[command(version, after_help = EXIT_STATUS)]
struct Args {
    /// MCAP or .db3 files, rosbag2 directories, or glob patterns ("bags/*.mcap").
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Session profile (TOML) overriding topics, frames and thresholds.
    /// Without it, each recording's own `X.profile.toml` beside `X.mcap`
    /// (or beside a bag directory `X/`) is used when there is one.
    #[arg(long)]
    profile: Option<PathBuf>,
    /// Print what was found: channels, cameras, frames, labels, keyframes.
    #[arg(long)]
    inspect: bool,
    /// Task name, overriding the recording's /task.
    #[arg(long)]
    task: Option<String>,
    /// The demo library directory.
    #[arg(long, env = "MP_LIBRARY", default_value = "mp-library")]
    library: PathBuf,
    /// Derive everything, write nothing.
    #[arg(long)]
    dry_run: bool,
    /// Ingest even recordings already in the library.
    #[arg(long)]
    force: bool,
    /// How instances are found: masks (the recording's instance masks;
    /// a camera without one is an error), geometric (the supporting plane,
    /// the gripper's own points and the parts split where distance or
    /// colour breaks; masks ignored), or auto (masks where every camera
    /// has one, geometric otherwise).
    #[arg(long, value_name = "MODE", value_parser = ["auto", "masks", "geometric"])]
    segment: Option<String>,
    /// With --inspect: write a Rerun recording of each input's first
    /// observation (open it with `rerun FILE`): the cameras' images and,
    /// segmented without masks, each instance in its own colour, the
    /// plane's band (grey) and the gripper's own points (magenta), one
    /// input per tick.
    #[cfg(feature = "rerun")]
    #[arg(long, value_name = "FILE.rrd", requires = "inspect")]
    rerun: Option<PathBuf>,
}

/// What `--inspect --rerun` shows of one input: its first observation's
/// camera frames and segmentation, and the instance lines printed.
struct Inspection {
    frames: Vec<mp_ingest::clouds::CameraFrame>,
    split: Option<mp_ingest::segment::Segmentation>,
    /// The recording's own mask ids by name (`/labels`), for a legend.
    labels: std::collections::BTreeMap<u32, String>,
    lines: Vec<String>,
}

fn segment_mode(s: &Option<String>) -> Option<mp_ingest::segment::Mode> {
    s.as_deref().and_then(|s| s.parse().ok())
}

const EXIT_STATUS: &str = "Exit status: 0 when every input was ingested (or was in the library \
already); 2 when some inputs failed (each named where it failed and again in a summary at the end; \
the rest were ingested); 1 when the run could not start (the library locked or unwritable, a bad profile). \
With --inspect: 0 when every input was read and has keyframes, 2 when some could not be read or have \
none (they would not ingest; each is named and the rest are still inspected).";

struct Totals {
    episodes: usize,
    steps: usize,
    samples: usize,
    points: usize,
    skipped: usize,
    failed: usize,
}

fn ingest(args: &Args, profile: &Profile) -> anyhow::Result<Totals> {
    let started = std::time::Instant::now();
    let options = mp_ingest::batch::Options {
        profile: args.profile.as_ref().map(|_| profile.clone()),
        task: args.task.clone(),
        force: args.force,
        dry_run: args.dry_run,
        segment: segment_mode(&args.segment),
    };
    let mut batch = Batch::open(&args.library, options, std::time::Duration::from_secs(60))?;
    let mut t = Totals {
        episodes: 0,
        steps: 0,
        samples: 0,
        points: 0,
        skipped: 0,
        failed: 0,
    };
    let size = |p: &Path| -> u64 {
        let files: Vec<PathBuf> = if p.is_dir() {
            std::fs::read_dir(p)
                .map(|rd| rd.flatten().map(|e| e.path()).collect())
                .unwrap_or_default()
        } else {
            vec![p.to_owned()]
        };
        files
            .iter()
            .filter_map(|f| std::fs::metadata(f).ok())
            .map(|m| m.len())
            .sum()
    };
    let total: u64 = args.inputs.iter().map(|p| size(p)).sum();
    let bar = mp_cli::progress::bar(
        total,
        "{bar:30} {binary_bytes}/{binary_total_bytes} {binary_bytes_per_sec} eta {eta} {msg}",
    );
    let say = |line: String| mp_cli::progress::say(&bar, line);
    let mut failures = Vec::new();
    for (k, input) in args.inputs.iter().enumerate() {
        say(format!("[{}/{}] {}", k + 1, args.inputs.len(), input.display()));
        bar.set_message(input.display().to_string());
        match batch.ingest(input, &mut |line| say(format!("  {line}"))) {
            Ok(Outcome::Known { hash }) => {
                t.skipped += 1;
                say(format!(
                    "  already in the library (content hash {hash}); --force ingests it again"
                ));
            }
            Ok(Outcome::Ingested {
                path,
                samples,
                steps,
                points,
                ..
            }) => {
                if let Some(path) = path {
                    say(format!("  wrote {samples} samples to {}", path.display()));
                }
                t.episodes += 1;
                t.steps += steps;
                t.points += points;
                t.samples += samples;
            }
            Err(e) => {
                // A failed input (a damaged file, a full disk) fails only
                // itself; the rest of the batch goes on.
                t.failed += 1;
                let why = mp_library::report::error_line(&e);
                let name = input.display().to_string();
                let why = mp_library::report::cause(&name, &why);
                say(format!("  skipped: {why}"));
                failures.push(format!("{name}: {why}"));
            }
        }
        bar.inc(size(input));
    }
    bar.finish_and_clear();
    eprintln!(
        "{} episode(s), {} step(s), {} sample(s), {} points in {:.1} s{}{}{}",
        t.episodes,
        t.steps,
        t.samples,
        t.points,
        started.elapsed().as_secs_f64(),
        if t.skipped > 0 {
            format!("; {} already in the library", t.skipped)
        } else {
            String::new()
        },
        if t.failed > 0 {
            format!("; {} failed", t.failed)
        } else {
            String::new()
        },
        if args.dry_run {
            " (dry run: nothing written)"
        } else {
            ""
        },
    );
    if !failures.is_empty() {
        eprintln!("failed inputs ({} of {}):", failures.len(), args.inputs.len());
        for f in &failures {
            eprintln!("  {f}");
        }
    }
    Ok(t)
}

/// Prints what `path` holds; with `keep`, also returns its first
/// observation for a viewer.
fn inspect(
    path: &Path,
    profile: &Profile,
    task: Option<&str>,
    keep: bool,
) -> anyhow::Result<(bool, Option<Inspection>)> {
    let s = Session::open(path, profile)?;
    println!("{}", path.display());
    println!("  duration {:.2} s, {} file(s)", s.rel(s.end), s.files.len());
    println!("  channels:");
    for c in s.channels.values() {
        let dur = (c.last - c.first) as f64 * 1e-9;
        let rate = if dur > 0.0 {
            (c.count - 1) as f64 / dur
        } else {
            0.0
        };
        println!(
            "    {:45} {:32} {:6} msgs {:6.1} Hz",
            c.topic, c.schema, c.count, rate
        );
    }
    println!("  cameras:");
    if let Some(why) = s.no_camera() {
        println!("    {why}");
    }
    for cam in &s.cameras {
        match &cam.info {
            Some(i) => println!(
                "    {:10} {}x{} fx {:.1} frame {}  ({}, {}, {})",
                cam.name,
                i.width,
                i.height,
                i.k[0],
                i.frame_id,
                cam.topics.color,
                cam.topics.depth,
                cam.topics.mask.as_deref().unwrap_or("no mask")
            ),
            None => println!("    {:10} no CameraInfo on {}", cam.name, cam.topics.info),
        }
        match (&cam.topics.depth_info, &cam.depth_info) {
            (Some(_), Some(d)) => println!(
                "    {:10} depth in its own camera ({}x{} fx {:.1} frame {}), registered to the colour",
                "", d.width, d.height, d.k[0], d.frame_id
            ),
            (Some(t), None) => println!("    {:10} no depth CameraInfo on {t}", ""),
            _ => {}
        }
    }
    println!("  tf:");
    for (parent, child, is_static, n) in s.tf.edges() {
        println!(
            "    {parent} -> {child} ({}, {n} samples)",
            if is_static { "static" } else { "dynamic" }
        );
    }
    println!(
        "  labels: {}",
        s.labels
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!(
        "  task: {}",
        task.or(s.task.as_deref()).unwrap_or("(none: pass --task)")
    );
    let found = keyframes(&s, profile);
    let ok = match &found {
        Ok((steps, origin)) => {
            println!("  keyframes ({:?}):", origin);
            for (k, st) in steps.iter().enumerate() {
                for kf in [&st.pick, &st.preplace, &st.place] {
                    let p = kf.tcp.translation.vector;
                    println!(
                        "    step {} {:8} t = {:7.3} s  tcp = ({:+.4}, {:+.4}, {:+.4})",
                        k + 1,
                        kf.phase.name(),
                        s.rel(kf.time),
                        p.x,
                        p.y,
                        p.z
                    );
                }
            }
            true
        }
        Err(e) => {
            println!("  keyframes: none ({e})");
            false
        }
    };
    let mut warnings = s.warnings.clone();
    // The first step's observation, or the recording's first frames.
    let t = match &found {
        Ok((steps, _)) => mp_ingest::demos::observation_times(&s, steps).first().copied(),
        Err(_) => None,
    }
    .unwrap_or(s.start + 100_000_000);
    let voxel = profile.voxel.unwrap_or(0.004);
    let mut kept = keep.then(|| Inspection {
        frames: Vec::new(),
        split: None,
        labels: s.labels.clone(),
        lines: Vec::new(),
    });
    let geometric = profile.geometric(&s.cameras)?;
    if geometric || keep {
        let splits = match kept.as_mut() {
            Some(k) => {
                let (frames, splits) =
                    mp_ingest::clouds::observe_split_frames(&s, profile, &[t], voxel, &mut warnings);
                k.frames = frames.into_iter().next().unwrap_or_default();
                splits
            }
            None => mp_ingest::clouds::observe_split(&s, profile, &[t], voxel, &mut warnings).1,
        };
        match splits.into_iter().next().flatten() {
            Some(Ok(split)) => {
                let head = format!(
                    "instances (geometric, t = {:.3} s; plane tilted {:.1}°, {} table and {} gripper points):",
                    s.rel(t),
                    split.plane.tilt_deg(),
                    split.table.len(),
                    split.gripper.len()
                );
                println!("  {head}");
                let mut lines = vec![head];
                for (id, c) in &split.instances {
                    let Some(look) = mp_infer::identity::Look::of(c) else {
                        continue;
                    };
                    let m = c.centroid();
                    let e = look.extent;
                    let colour = look.colour.map_or("no colour".to_owned(), |k| {
                        format!("colour ({:.0}, {:.0}, {:.0})", k[0], k[1], k[2])
                    });
                    let line = format!(
                        "#{id:<3} {:6} points  {:.3} x {:.3} x {:.3} m  {colour}  at ({:+.3}, {:+.3}, {:+.3})",
                        c.len(),
                        e[0],
                        e[1],
                        e[2],
                        m.x,
                        m.y,
                        m.z
                    );
                    println!("    {line}");
                    lines.push(line);
                }
                if let Some(k) = kept.as_mut() {
                    mp_ingest::clouds::label_frames(&mut k.frames, &split.instances, 1.5 * voxel);
                    k.lines = lines;
                    k.split = Some(split);
                }
            }
            Some(Err(e)) => println!("  instances: none ({e})"),
            // With masks, the viewer shows the cameras only.
            None if !geometric => {}
            None => println!("  instances: none (no frames at t = {:.3} s)", s.rel(t)),
        }
    }
    for w in &warnings {
        println!("  warning: {w}");
    }
    Ok((ok, kept))
}

/// Logs one inspected input at `tick` of an `--inspect --rerun` recording.
#[cfg(feature = "rerun")]
fn show(rec: &mp_viz::RecordingStream, tick: i64, path: &Path, k: &Inspection) -> anyhow::Result<()> {
    let file = path
        .file_name()
        .map_or(path.display().to_string(), |f| f.to_string_lossy().into_owned());
    let cams = mp_cli::recording::camera_views(&k.frames);
    let seg = k.split.as_ref().map(|s| mp_viz::Segmented {
        instances: &s.instances,
        table: &s.table,
        gripper: &s.gripper,
        choice: None,
    });
    mp_viz::log_scene(rec, tick, &file, &cams, seg.as_ref(), &k.labels, &k.lines)?;
    Ok(())
}

fn main() -> ExitCode {
    let mut args = Args::parse();
    args.inputs = mp_ingest::session::expand_inputs(&args.inputs);
    let run = || -> anyhow::Result<bool> {
        let profile = match &args.profile {
            Some(p) => Profile::load(p)?,
            None => Profile::default(),
        };
        if !args.inspect {
            let t = ingest(&args, &profile)?;
            // Any input that failed makes the run fail, after the rest
            // were ingested.
            return Ok(t.failed == 0);
        }
        // An input that cannot be read is named and the rest are still
        // inspected; it, or one with no keyframes (it would not ingest),
        // makes the exit status 2.
        let mut all = true;
        #[cfg(feature = "rerun")]
        let viewer = match &args.rerun {
            Some(p) => Some(mp_viz::open(
                "matchpolicy inspection",
                &mp_viz::Sink::File(p.clone()),
            )?),
            None => None,
        };
        #[cfg(feature = "rerun")]
        let keep = viewer.is_some();
        #[cfg(not(feature = "rerun"))]
        let keep = false;
        #[cfg(feature = "rerun")]
        let mut cameras = std::collections::BTreeSet::new();
        for (_tick, input) in args.inputs.iter().enumerate() {
            let given = args.profile.as_ref().map(|_| &profile);
            let inspected = Profile::for_recording(given, input)
                .map_err(anyhow::Error::from)
                .and_then(|(profile, _)| {
                    inspect(
                        input,
                        &profile.segmenting(segment_mode(&args.segment)),
                        args.task.as_deref(),
                        keep,
                    )
                })
                .with_context(|| format!("inspecting {}", input.display()));
            #[cfg(feature = "rerun")]
            let inspected = inspected.and_then(|(ok, kept)| {
                if let (Some(rec), Some(k)) = (&viewer, &kept) {
                    cameras.extend(k.frames.iter().map(|f| mp_viz::library::slug(&f.camera)));
                    show(rec, _tick as i64, input, k)?;
                }
                Ok((ok, kept))
            });
            match inspected.map(|(ok, _)| ok) {
                Ok(ok) => all &= ok,
                Err(e) => {
                    eprintln!("error: {}", mp_library::report::one_line(e.chain()));
                    all = false;
                }
            }
        }
        #[cfg(feature = "rerun")]
        if let (Some(rec), Some(p)) = (&viewer, &args.rerun) {
            let layout = mp_viz::Layout::Inspection {
                cameras: cameras.into_iter().collect(),
            };
            mp_viz::finish(rec, "the Rerun recording", &layout)?;
            eprintln!("wrote {} (open it with `rerun {}`)", p.display(), p.display());
        }
        Ok(all)
    };
    match run() {
        Ok(true) => ExitCode::SUCCESS,
        // Some inputs failed, after the rest were done.
        Ok(false) => ExitCode::from(2),
        Err(e) => {
            eprintln!("mp-ingest: {}", mp_library::report::one_line(e.chain()));
            ExitCode::from(1)
        }
    }
}
