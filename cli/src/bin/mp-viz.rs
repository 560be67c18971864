//! `mp-viz`: Rerun recordings of matchpolicy data.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use mp_cli::episode::ObservedFrames;
use mp_ingest::Profile;
use mp_viz::library::SourceFrames;
use mp_viz::{Layout, Sink};

/// Writes Rerun recordings (.rrd) of matchpolicy data, or streams them to
/// a viewer. Open a file with `rerun FILE.rrd`.
///
/// Inference runs are recorded by `mp-infer --rerun out.rrd`.
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Every demo sample of a library: P_ab per task and key, parts a
    /// (blue) and b (orange) told apart; step through a key's demos on
    /// the `sample` timeline. Beside them, each demo step's camera frames
    /// (colour, depth, mask, and what the front end removed), read again
    /// from the recording the library names when it is at hand.
    ///
    /// Example: mp-viz library mp-library --out library.rrd
    Library {
        /// The library directory (as written by mp-ingest).
        #[arg(env = "MP_LIBRARY", default_value = "mp-library")]
        dir: PathBuf,
        /// Write this .rrd file.
        #[arg(long, conflicts_with_all = ["spawn", "connect"])]
        out: Option<PathBuf>,
        /// Start a Rerun viewer (`rerun` on PATH) and stream to it.
        #[arg(long)]
        spawn: bool,
        /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
        #[arg(long)]
        connect: Option<String>,
        /// Only this task.
        #[arg(long)]
        task: Option<String>,
    },
}

fn sink(out: Option<PathBuf>, spawn: bool, connect: Option<String>) -> anyhow::Result<Sink> {
    match (out, spawn, connect) {
        (Some(p), _, _) => Ok(Sink::File(p)),
        (None, true, _) => Ok(Sink::Spawn),
        (None, false, Some(u)) => Ok(Sink::Connect(u)),
        (None, false, None) => {
            anyhow::bail!("say where the recording goes: --out FILE.rrd, --spawn or --connect URL")
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        Command::Library {
            dir,
            out,
            spawn,
            connect,
            task,
        } => {
            let sink = sink(out, spawn, connect)?;
            let lib = mp_library::store::Library::new(&dir);
            let (mut samples, unreadable) = lib
                .readable()
                .with_context(|| format!("reading the library {}", dir.display()))?;
            for e in &unreadable {
                eprintln!("warning: {e}; that file's demos are left out");
            }
            if let Some(t) = &task {
                samples.retain(|s| &s.task == t);
            }
            if samples.is_empty() {
                anyhow::bail!(
                    "{}: no demo samples{}",
                    dir.display(),
                    task.map_or(String::new(), |t| format!(" for task '{t}'"))
                );
            }
            // The frames each demo step was cut from, where its recording
            // is at hand (the library names it as it was ingested).
            let mut steps: Vec<(String, u32, f64)> = samples
                .iter()
                .map(|s| (s.source.clone(), s.step, s.voxel))
                .collect();
            steps.sort_by(|a, b| (&a.0, a.1).cmp(&(&b.0, b.1)));
            steps.dedup_by(|a, b| a.0 == b.0 && a.1 == b.1);
            let mut read: BTreeMap<String, Result<ObservedFrames, String>> = BTreeMap::new();
            for (source, _, voxel) in &steps {
                if read.contains_key(source) {
                    continue;
                }
                let path = Path::new(source);
                let frames = if !path.exists() {
                    Err(format!("its recording {source} is not at hand"))
                } else {
                    Profile::for_recording(None, path)
                        .map_err(|e| e.to_string())
                        .and_then(|(p, _)| mp_cli::observation_frames(path, &p, *voxel))
                        .map_err(|e| format!("{source}: {e}"))
                };
                if let Err(e) = &frames {
                    eprintln!("note: {e}; its demos are shown without camera frames");
                }
                read.insert(source.clone(), frames);
            }
            let frames: Vec<SourceFrames> = steps
                .iter()
                .map(|(source, step, _)| SourceFrames {
                    source,
                    step: *step,
                    labels: read[source].as_ref().ok().map(|f| &f.1),
                    cameras: match &read[source] {
                        Ok((f, _)) => (*step as usize)
                            .checked_sub(1)
                            .and_then(|k| f.get(k))
                            .map(|f| mp_cli::recording::camera_views(f))
                            .ok_or_else(|| format!("{source} has no observation for step {step}")),
                        Err(e) => Err(e.clone()),
                    },
                })
                .collect();
            let rec = mp_viz::open("matchpolicy library", &sink)?;
            let cameras = mp_viz::library::log_library(&rec, &samples, &frames)?;
            mp_viz::finish(&rec, "the recording", &Layout::Library { cameras })?;
            if let Sink::File(p) = &sink {
                println!("{}: {} samples", p.display(), samples.len());
            }
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mp-viz: {}", mp_library::report::one_line(e.chain()));
            ExitCode::from(1)
        }
    }
}
