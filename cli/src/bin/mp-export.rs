//! `mp-export`: recorded sessions into the formats learned policies train
//! on. Today one: a LeRobot v3.0 dataset.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use mp_ingest::Profile;
use mp_ingest::lerobot::{Exporter, Options};

/// Exports robot sessions recorded as plain ROS 2 MCAP (files or rosbag2
/// directories, as mp-ingest reads them) for learned baselines.
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(subcommand)]
    format: Format,
}

#[derive(Subcommand)]
enum Format {
    /// A LeRobot v3.0 dataset (what `lerobot` 0.4 and later read), one
    /// episode per session, keyframes included.
    ///
    /// Frames are put on a uniform clock at --fps: every stream (each
    /// camera's colour, the gripper) is taken at or just before each
    /// tick, and a stream with no message within half a tick is an error
    /// naming it, not a silent gap. Timestamps are exactly
    /// frame_index / fps.
    ///
    /// Features:
    ///   observation.state        TCP x y z (m, world frame), qx qy qz qw, gripper opening (m)
    ///   action                   the next frame's observation.state
    ///   observation.images.CAM   colour per camera, PNG in the Parquet
    ///   keyframe.phase           0 approach, 1 pick, 2 preplace, 3 place (last keyframe reached)
    ///   keyframe.next_pose       TCP pose of the next keyframe (x y z qx qy qz qw)
    ///   keyframe.is_keyframe     1 on the frame nearest a keyframe
    ///
    /// Load it with: LeRobotDataset("local/NAME", root="DIR")
    ///
    /// Examples:
    ///   mp-export lerobot --out demos-lerobot session.mcap
    ///   mp-export lerobot --out ds --fps 10 --profile robot.toml "bags/run_*"
    #[command(verbatim_doc_comment, after_help = EXIT_STATUS)]
    Lerobot {
        /// The dataset directory to create (it must not exist, unless
        /// --force). Written beside it first, moved into place at the end.
        #[arg(long)]
        out: PathBuf,
        /// Frames per second [default: the first session's slowest camera].
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..=1000))]
        fps: Option<u32>,
        /// Session profile (TOML) overriding topics and frames; without it,
        /// each recording's own `X.profile.toml` when there is one.
        #[arg(long)]
        profile: Option<PathBuf>,
        /// Task string for every episode, overriding the recordings' /task.
        #[arg(long)]
        task: Option<String>,
        /// `robot_type` in meta/info.json.
        #[arg(long)]
        robot_type: Option<String>,
        /// Replace an existing dataset at --out (only once the new one is
        /// written).
        #[arg(long)]
        force: bool,
        /// MCAP files, rosbag2 directories, or glob patterns.
        #[arg(required = true)]
        sessions: Vec<PathBuf>,
    },
}

const EXIT_STATUS: &str = "Exit status: 0 when every session was exported; 2 when some failed (each \
named with its file, topic and cause; the rest were exported); 1 when nothing could be written.";

fn main() -> ExitCode {
    let Format::Lerobot {
        out,
        fps,
        profile,
        task,
        robot_type,
        force,
        sessions,
    } = Args::parse().format;
    let sessions = mp_ingest::session::expand_inputs(&sessions);
    let run = || -> anyhow::Result<bool> {
        let given = profile.as_ref().map(|p| Profile::load(p)).transpose()?;
        let started = std::time::Instant::now();
        let mut exporter = Exporter::create(
            &out,
            force,
            Options {
                fps,
                task,
                robot_type,
            },
        )?;
        let bar = mp_cli::progress::bar(0, "{bar:30} {pos}/{len} frames {per_sec} eta {eta} {msg}");
        let say = |line: String| mp_cli::progress::say(&bar, line);
        let mut failures = Vec::new();
        let mut read = 0u64;
        for (k, input) in sessions.iter().enumerate() {
            say(format!("[{}/{}] {}", k + 1, sessions.len(), input.display()));
            bar.set_message(input.display().to_string());
            let done = Profile::for_recording(given.as_ref(), input)
                .map_err(anyhow::Error::from)
                .and_then(|(profile, _)| {
                    let mut progress = |done: usize, frames: usize| {
                        bar.set_length(frames as u64);
                        bar.set_position(done as u64);
                    };
                    Ok(exporter.add(input, &profile, &mut progress)?)
                });
            match done {
                Ok(e) => {
                    read += e.input_bytes;
                    say(format!(
                        "  episode {}: {} frames at {} Hz, {} camera(s) ({}), {} step(s); stalest frame {:.0} ms",
                        e.index,
                        e.frames,
                        e.fps,
                        e.cameras.len(),
                        e.cameras.join(", "),
                        e.steps,
                        e.worst_delay * 1e3
                    ));
                }
                Err(e) => {
                    let why = mp_library::report::one_line(e.chain());
                    say(format!("  skipped: {why}"));
                    failures.push(why);
                }
            }
        }
        bar.finish_and_clear();
        let exported = exporter.episodes();
        let written = exporter.finish()?;
        let secs = started.elapsed().as_secs_f64();
        eprintln!(
            "wrote {} episode(s), {} frames, {:.1} MB to {} in {:.1} s ({:.1} MB/s of recordings read){}",
            written.episodes,
            written.frames,
            written.bytes as f64 / 1e6,
            written.path.display(),
            secs,
            read as f64 / 1e6 / secs.max(1e-9),
            if failures.is_empty() {
                String::new()
            } else {
                format!("; {} of {} failed", failures.len(), exported + failures.len())
            }
        );
        if !failures.is_empty() {
            eprintln!("failed sessions:");
            for f in &failures {
                eprintln!("  {f}");
            }
        }
        Ok(failures.is_empty())
    };
    match run() {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(2),
        Err(e) => {
            eprintln!("mp-export: {}", mp_library::report::one_line(e.chain()));
            ExitCode::from(1)
        }
    }
}
