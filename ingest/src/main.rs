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
/// This version inspects sessions (--inspect); writing segmented clouds into
/// the Parquet demo library is the next step and not built yet.
///
/// Examples:
///   mp-ingest --inspect session.mcap
///   mp-ingest --inspect --profile robot.toml bags/run_0/
#[derive(Parser)]
#[command(version)]
struct Args {
    /// MCAP files or rosbag2 directories.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Session profile (TOML) overriding topics, frames and thresholds.
    #[arg(long)]
    profile: Option<PathBuf>,
    /// Print what was found: channels, cameras, frames, labels, keyframes.
    #[arg(long)]
    inspect: bool,
    /// Task name, overriding the recording's /task.
    #[arg(long)]
    task: Option<String>,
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
    let args = Args::parse();
    let run = || -> anyhow::Result<bool> {
        let profile = match &args.profile {
            Some(p) => Profile::load(p)?,
            None => Profile::default(),
        };
        if !args.inspect {
            anyhow::bail!(
                "writing the demo library is not built yet; run with --inspect to see what would be ingested"
            );
        }
        let mut all = true;
        for input in &args.inputs {
            all &= inspect(input, &profile, args.task.as_deref())
                .with_context(|| format!("inspecting {}", input.display()))?;
        }
        Ok(all)
    };
    match run() {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("mp-ingest: {e:#}");
            ExitCode::from(1)
        }
    }
}
