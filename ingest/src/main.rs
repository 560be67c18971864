//! `mp-ingest`: robot sessions (MCAP / rosbag2) into the demo library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use mp_ingest::{Profile, Session, keyframes};

/// Reads robot sessions recorded as plain ROS 2 MCAP (a `ros2 bag record`
/// file, or its rosbag2 directory) and derives the demonstration: cameras,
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
#[command(version)]
struct Args {
    /// MCAP files, rosbag2 directories, or glob patterns ("bags/*.mcap").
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
}

/// One input read into demo samples, not yet written.
struct Ingested {
    hash: String,
    /// The file name in the library (the hash, made unique under --force).
    name: String,
    samples: Vec<mp_library::DemoSample>,
    steps: usize,
}

/// The content hash of a recording: its files as the session reads them
/// (a bag's metadata.yaml list), so stray files beside it change nothing.
fn source_hash(path: &Path) -> anyhow::Result<String> {
    let (files, _) = mp_ingest::session::mcap_files(path)?;
    let mut bytes = Vec::new();
    for f in files {
        bytes.push(mp_ingest::session::file_bytes(&f).with_context(|| format!("reading {}", f.display()))?);
    }
    Ok(mp_ingest::demos::content_hash(bytes.iter().map(|b| &b[..])))
}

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
    let lib = mp_library::store::Library::new(&args.library);
    let lock = if args.dry_run {
        None
    } else {
        Some(lib.lock(std::time::Duration::from_secs(60))?)
    };
    // Grows as the batch goes: the same recording twice in one batch (a
    // file and its copy, a bag directory and its .mcap) is ingested once.
    let mut known = lib.source_hashes()?;
    let now_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0);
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
    // Per-file lines go above the bar; the bar is hidden when stderr is
    // not a terminal (CI logs, pipes).
    let bar = indicatif::ProgressBar::new(total).with_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {binary_bytes}/{binary_total_bytes} {binary_bytes_per_sec} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // A hidden bar drops what `println` gives it: print those lines
    // ourselves, or warnings and per-file errors vanish from logs.
    macro_rules! say {
        ($($t:tt)*) => {
            if bar.is_hidden() {
                eprintln!($($t)*);
            } else {
                bar.println(format!($($t)*));
            }
        };
    }
    for (k, input) in args.inputs.iter().enumerate() {
        say!("[{}/{}] {}", k + 1, args.inputs.len(), input.display());
        bar.set_message(input.display().to_string());
        let result = (|| -> anyhow::Result<Option<Ingested>> {
            let hash = source_hash(input)?;
            if known.contains(&hash) && !args.force {
                say!("  already in the library (content hash {hash}); --force ingests it again");
                return Ok(None);
            }
            let given = args.profile.as_ref().map(|_| profile);
            let (profile, beside) = Profile::for_recording(given, input)?;
            let profile = &profile;
            if let Some(p) = beside {
                say!("  profile: {} (beside the recording)", p.display());
            }
            let session = Session::open(input, profile)?;
            for w in &session.warnings {
                say!("  warning: {w}");
            }
            let demo = mp_ingest::demos::demonstration(
                &session,
                profile,
                args.task.as_deref(),
                &input.display().to_string(),
                &hash,
                now_ms,
            )
            .map_err(|e| match session.warnings.first() {
                // A damaged recording fails for what the damage took away
                // (the task, the gripper): the damage is the cause.
                Some(w) => anyhow::anyhow!("{e}; the recording is damaged: {w}"),
                None => e.into(),
            })?;
            for w in &demo.warnings {
                say!("  warning: {w}");
            }
            for s in demo.samples.iter().filter(|s| s.phase == mp_library::Phase::Pick) {
                say!(
                    "  step {}: {} ({} points) onto {}",
                    s.step,
                    s.object,
                    s.part_b.len(),
                    s.placement
                );
            }
            let name = if known.contains(&hash) {
                format!("{hash}-{now_ms}-{k}")
            } else {
                hash.clone()
            };
            Ok(Some(Ingested {
                hash,
                name,
                samples: demo.samples,
                steps: demo.steps.len(),
            }))
        })();
        match result {
            Ok(None) => t.skipped += 1,
            Ok(Some(Ingested {
                hash,
                name,
                samples,
                steps,
            })) => {
                if let Some(lock) = &lock {
                    let task = samples.first().map(|s| s.task.clone()).unwrap_or_default();
                    // A write that fails (a full disk) fails this input;
                    // the rest of the batch goes on.
                    match lib.append(&task, &name, &samples, lock) {
                        Ok(path) => say!("  wrote {} samples to {}", samples.len(), path.display()),
                        Err(e) => {
                            t.failed += 1;
                            say!("  skipped: {e}");
                            bar.inc(size(input));
                            continue;
                        }
                    }
                }
                known.insert(hash);
                t.episodes += 1;
                t.steps += steps;
                t.points += samples
                    .iter()
                    .map(|s| s.part_a.len() + s.part_b.len())
                    .sum::<usize>();
                t.samples += samples.len();
            }
            Err(e) => {
                t.failed += 1;
                say!("  skipped: {}", mp_library::report::one_line(e.chain()));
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
    Ok(t)
}

fn inspect(path: &Path, profile: &Profile, task: Option<&str>) -> anyhow::Result<bool> {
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
                cam.topics.mask
            ),
            None => println!("    {:10} no CameraInfo on {}", cam.name, cam.topics.info),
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
    let ok = match keyframes(&s, profile) {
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
    for w in &s.warnings {
        println!("  warning: {w}");
    }
    Ok(ok)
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
        let mut all = true;
        for input in &args.inputs {
            let given = args.profile.as_ref().map(|_| &profile);
            let (profile, _) = Profile::for_recording(given, input)?;
            all &= inspect(input, &profile, args.task.as_deref())
                .with_context(|| format!("inspecting {}", input.display()))?;
        }
        Ok(all)
    };
    match run() {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("mp-ingest: {}", mp_library::report::one_line(e.chain()));
            ExitCode::from(1)
        }
    }
}
