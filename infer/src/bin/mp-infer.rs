//! `mp-infer`: the Match Policy on new logs.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use mp_infer::policy::{DemoBank, PolicyConfig, infer_log};
use mp_ingest::Profile;
use mp_library::pose::{pose_error, to_row_major};

/// Runs the Match Policy on logs (MCAP files or rosbag2 directories): for
/// each step, the observed object and placement are registered onto the
/// library's demos for the step's keys, and the pick, preplace and place
/// TCP poses are printed (world frame). Where a log holds the expert's own
/// keyframes, the errors against them and a per-task success table follow.
///
/// Example: mp-infer --library mp-library --csv predictions.csv test/*.mcap
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Logs to run on.
    #[arg(required = true)]
    logs: Vec<PathBuf>,
    #[arg(long, env = "MP_LIBRARY", default_value = "mp-library")]
    library: PathBuf,
    /// RANSAC seeds per demo.
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// Use the first N demos per key.
    #[arg(long)]
    demos: Option<usize>,
    /// Below this mean fitness a step is reported as "no confident action".
    #[arg(long, default_value_t = 0.3)]
    min_fitness: f64,
    #[arg(long)]
    task: Option<String>,
    #[arg(long)]
    profile: Option<PathBuf>,
    /// One row per episode, step and phase: episode, step, phase, m00..m33.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Success tolerance: metres.
    #[arg(long, default_value_t = 0.01)]
    tol_translation: f64,
    /// Success tolerance: degrees.
    #[arg(long, default_value_t = 10.0)]
    tol_rotation: f64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
}

/// Per task and phase: successes, count, summed translation and rotation
/// errors.
type Tally = (usize, usize, f64, f64);

fn run(args: &Args) -> anyhow::Result<bool> {
    if let Some(j) = args.jobs {
        rayon::ThreadPoolBuilder::new().num_threads(j).build_global()?;
    }
    let profile = match &args.profile {
        Some(p) => Profile::load(p)?,
        None => Profile::default(),
    };
    let lib = mp_library::store::Library::new(&args.library);
    let samples = lib
        .all()
        .with_context(|| format!("reading the library {}", args.library.display()))?;
    if samples.is_empty() {
        anyhow::bail!(
            "{}: the library is empty (mp-ingest adds demos)",
            args.library.display()
        );
    }
    let cfg = PolicyConfig {
        seeds: args.seeds,
        demos: args.demos,
        min_fitness: args.min_fitness,
        ..PolicyConfig::default()
    };
    let bank = DemoBank::new(samples, &cfg);
    let mut csv = match &args.csv {
        Some(p) => {
            let mut f = std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?;
            write!(f, "episode,step,phase")?;
            for r in 0..4 {
                for c in 0..4 {
                    write!(f, ",m{r}{c}")?;
                }
            }
            writeln!(f)?;
            Some(f)
        }
        None => None,
    };
    let mut table: BTreeMap<String, BTreeMap<String, Tally>> = BTreeMap::new();
    let mut any = false;
    for log in &args.logs {
        let started = std::time::Instant::now();
        match infer_log(log, &profile, &bank, &cfg, args.task.as_deref()) {
            Err(e) => println!("{}: error: {e}", log.display()),
            Ok((task, preds)) => {
                any = true;
                for p in &preds {
                    match (&p.tcp, &p.error) {
                        (Some(tcp), _) => {
                            let t = tcp.translation.vector;
                            let err = p.expert.map(|e| pose_error(&e, tcp));
                            println!(
                                "{} step {} {:8} tcp ({:+.3}, {:+.3}, {:+.3}) fitness {:.3}{}",
                                log.display(),
                                p.step,
                                p.phase,
                                t.x,
                                t.y,
                                t.z,
                                p.fitness,
                                err.map_or(String::new(), |(te, re)| format!(
                                    "  error {:.1} mm {:.1}°",
                                    te * 1e3,
                                    re
                                ))
                            );
                            if let Some(f) = csv.as_mut() {
                                write!(f, "{},{},{}", log.display(), p.step, p.phase)?;
                                for v in to_row_major(tcp) {
                                    write!(f, ",{v}")?;
                                }
                                writeln!(f)?;
                            }
                            if let Some((te, re)) = err {
                                let e = table
                                    .entry(task.clone())
                                    .or_default()
                                    .entry(p.phase.clone())
                                    .or_default();
                                e.0 += (te <= args.tol_translation && re <= args.tol_rotation) as usize;
                                e.1 += 1;
                                e.2 += te;
                                e.3 += re;
                            }
                        }
                        (None, Some(e)) => println!("{} step {} {:8} {e}", log.display(), p.step, p.phase),
                        (None, None) => {}
                    }
                }
                println!("{}: {:.2} s", log.display(), started.elapsed().as_secs_f64());
            }
        }
    }
    if !table.is_empty() {
        println!(
            "\nsuccess at {} cm / {}° against the expert's keyframes:",
            args.tol_translation * 100.0,
            args.tol_rotation
        );
        println!(
            "{:16} {:9} {:>9} {:>10} {:>9}",
            "task", "phase", "success", "mean mm", "mean °"
        );
        for (task, phases) in &table {
            for (phase, (ok, n, te, re)) in phases {
                println!(
                    "{task:16} {phase:9} {:>4}/{:<4} {:>10.1} {:>9.1}",
                    ok,
                    n,
                    te / *n as f64 * 1e3,
                    re / *n as f64
                );
            }
        }
    }
    Ok(any)
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("mp-infer: {e:#}");
            ExitCode::from(1)
        }
    }
}
