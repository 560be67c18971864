//! `mp-infer`: the Match Policy on new logs.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use mp_cli::{infer_log, write_csv};
use mp_infer::policy::{DemoBank, Episode, PolicyConfig, Variant};
use mp_ingest::Profile;
use mp_library::pose::pose_error;
use mp_library::predictions::PredictionRecord;
use rayon::prelude::*;

/// Runs the Match Policy on logs (MCAP or .db3 files, rosbag2 directories): for
/// each step, the observed object and placement are registered onto the
/// library's demos for the step's keys, and the pick, preplace and place
/// TCP poses are printed (world frame). Where a log holds the expert's own
/// keyframes, the errors against them and a per-task success table follow.
///
/// A log that fails (unreadable, a task the library lacks, a part out of
/// view) is reported on its own line; the rest of the batch goes on.
///
/// Examples:
///   mp-infer --library mp-library --out predictions.parquet test/*.mcap
///   mp-infer --holdout --demos 10            (leave-one-out over the library)
///   mp-infer --rerun run.rrd test/ep0.mcap   (then: rerun run.rrd)
///   mp-infer --shard 0/4 --out preds/ 'logs/**/*.mcap'   (one of 4 machines)
#[derive(Parser)]
#[command(version, verbatim_doc_comment, after_help = EXIT_STATUS)]
struct Args {
    /// Logs to run on (files, rosbag2 directories, or glob patterns).
    #[arg(required_unless_present = "holdout")]
    logs: Vec<PathBuf>,
    #[arg(long, env = "MP_LIBRARY", default_value = "mp-library")]
    library: PathBuf,
    /// RANSAC seeds per demo.
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// Use the first N demos per key and task (tasks that share a key,
    /// such as "pick up the red block", each keep their own N).
    #[arg(long)]
    demos: Option<usize>,
    /// Register every demo. By default demos are registered one at a time
    /// and the rest skipped once each key's best match is sure (its print
    /// agreeing, and every part at fitness 0.98, 0.95 for a large part
    /// whose seeds agreed, or a second demo giving the same action; a
    /// small part's fit waits for a second demo where there is one): 2-4x
    /// faster at 10 demos, the same success on the benchmark tasks.
    #[arg(long)]
    all_demos: bool,
    /// Below this mean fitness a step is reported as "no confident action".
    #[arg(long, default_value_t = 0.3)]
    min_fitness: f64,
    /// part-aware: each observed part onto its own part of P_ab (the
    /// default, measured better); whole: onto the whole P_ab (the paper's).
    #[arg(long, value_enum, default_value_t = VariantArg::PartAware)]
    variant: VariantArg,
    /// Leave-one-episode-out over the library's own sessions: each source
    /// recording is run against the demos of all the others.
    #[arg(long)]
    holdout: bool,
    /// Task name for every log, overriding each log's task topic (`/task`
    /// by default): how a log recorded without one (a robot's own bag)
    /// finds its demos.
    #[arg(long)]
    task: Option<String>,
    /// Session profile (TOML) for every log. Without it, each log's own
    /// `X.profile.toml` beside `X.mcap` is used when there is one.
    #[arg(long)]
    profile: Option<PathBuf>,
    /// How a log's instances are found (a library built from masked demos
    /// serves mask-free logs alike): masks (the recording's instance masks;
    /// a camera without one is an error), geometric (the supporting plane,
    /// the gripper's own points and the parts split where distance or
    /// colour breaks; masks ignored), or auto (masks where every camera
    /// has one, geometric otherwise).
    #[arg(long, value_name = "MODE", value_parser = ["auto", "masks", "geometric"])]
    segment: Option<String>,

    /// Predictions as Parquet (one row per episode, step and phase).
    #[arg(long)]
    out: Option<PathBuf>,
    /// One row per episode, step and phase: episode, step, phase, m00..m33.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Write a Rerun recording of the run (open it with `rerun FILE`).
    #[cfg(feature = "rerun")]
    #[arg(long)]
    rerun: Option<PathBuf>,
    /// Stream the recording to a newly started Rerun viewer.
    #[cfg(feature = "rerun")]
    #[arg(long, conflicts_with = "rerun")]
    spawn: bool,
    /// Stream the recording to a running viewer (its gRPC URL).
    #[cfg(feature = "rerun")]
    #[arg(long, conflicts_with_all = ["rerun", "spawn"])]
    connect: Option<String>,
    /// Also print a per-task success table against the expert's exact
    /// keyframe poses, where the logs hold them. It is not symmetry-aware
    /// (a roll turned about its own axis counts as a miss), so it is off by
    /// default: `mp-datasets score` judges synthetic sessions symmetry-aware.
    #[arg(long)]
    plain_table: bool,
    /// Success tolerance of --plain-table: metres.
    #[arg(long, default_value_t = 0.01)]
    tol_translation: f64,
    /// Success tolerance of --plain-table: degrees.
    #[arg(long, default_value_t = 10.0)]
    tol_rotation: f64,
    /// Run only shard I of N (0 <= I < N): the logs whose content hash
    /// falls in it, whatever order they are given in, so N machines given
    /// the same list split it without talking. With --out DIR, the shard's
    /// predictions go to DIR/shard_count=N/shard=I/predictions.parquet
    /// (hive partitions: read DIR as one dataset).
    #[arg(long, value_parser = parse_shard)]
    shard: Option<Shard>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
}

const EXIT_STATUS: &str = "Exit status: 0 when every log was inferred; 2 when some logs failed or gave no action at all \
(each named on its own line and again in a summary at the end; the rest were inferred and written); \
1 when the run could not start or write (no library, a bad profile, an unwritable output).";

/// One of N shards of the inputs.
#[derive(Clone, Copy, Debug)]
struct Shard {
    index: u64,
    count: u64,
}

fn parse_shard(s: &str) -> Result<Shard, String> {
    let (i, n) = s.split_once('/').ok_or("expected I/N, e.g. 0/4")?;
    let index: u64 = i
        .trim()
        .parse()
        .map_err(|_| format!("'{i}' is not a shard index"))?;
    let count: u64 = n
        .trim()
        .parse()
        .map_err(|_| format!("'{n}' is not a shard count"))?;
    if count == 0 || index >= count {
        return Err(format!("shard {index}/{count}: need 0 <= I < N"));
    }
    Ok(Shard { index, count })
}

impl Shard {
    /// Whether a log belongs to this shard: by its content hash (the
    /// library's), so renaming or reordering the inputs moves nothing; an
    /// unreadable log goes by its name, so its error row is in one shard.
    ///
    /// A log this machine cannot read may be readable on another, which
    /// then shards it by content: it could be inferred twice or not at
    /// all, so the fallback is said on stderr.
    fn holds(&self, log: &str) -> bool {
        let by_name = || {
            let h = mp_ingest::demos::content_hash([log.as_bytes()]);
            u64::from_str_radix(&h, 16).unwrap_or(0)
        };
        let key = match mp_ingest::batch::source_hash(std::path::Path::new(log)) {
            Ok(h) => u64::from_str_radix(&h, 16).unwrap_or_else(|_| by_name()),
            Err(e) => {
                eprintln!(
                    "warning: {log}: sharded by its name, not its content, since it cannot be read here ({e}); \
                     if another shard's machine can read it, it may be inferred there too"
                );
                by_name()
            }
        };
        key % self.count == self.index
    }

    /// Where this shard's predictions go under the output directory.
    fn file(&self, dir: &std::path::Path) -> PathBuf {
        dir.join(format!("shard_count={}", self.count))
            .join(format!("shard={}", self.index))
            .join("predictions.parquet")
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum VariantArg {
    PartAware,
    Whole,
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
    let (samples, unreadable) = lib
        .readable()
        .with_context(|| format!("reading the library {}", args.library.display()))?;
    for e in &unreadable {
        eprintln!("warning: {e}; that file's demos are left out");
    }
    if samples.is_empty() {
        anyhow::bail!(
            "{}: the library is empty (mp-ingest adds demos)",
            args.library.display()
        );
    }
    let cfg = PolicyConfig {
        seeds: args.seeds,
        demos: args.demos,
        demos_per_round: if args.all_demos {
            None
        } else {
            PolicyConfig::default().demos_per_round
        },
        min_fitness: args.min_fitness,
        variant: match args.variant {
            VariantArg::PartAware => Variant::PartAware,
            VariantArg::Whole => Variant::Whole,
        },
        ..PolicyConfig::default()
    };
    // (log, demos to leave out)
    let jobs: Vec<(String, Option<String>)> = if args.holdout {
        let mut seen = BTreeMap::new();
        for s in &samples {
            seen.entry(s.source.clone()).or_insert(s.source_hash.clone());
        }
        seen.into_iter().map(|(src, h)| (src, Some(h))).collect()
    } else {
        mp_ingest::session::expand_inputs(&args.logs)
            .into_iter()
            .map(|l| (l.display().to_string(), None))
            .collect()
    };
    let jobs: Vec<(String, Option<String>)> = match args.shard {
        None => jobs,
        Some(shard) => {
            let keep: Vec<bool> = jobs.par_iter().map(|(log, _)| shard.holds(log)).collect();
            jobs.into_iter()
                .zip(keep)
                .filter(|(_, k)| *k)
                .map(|(j, _)| j)
                .collect()
        }
    };
    let gripper = samples
        .iter()
        .find(|s| s.phase == mp_library::Phase::Pick)
        .map(|s| s.part_a.clone());
    let bank = DemoBank::new(samples, &cfg);

    let bar = mp_cli::progress::bar(
        jobs.len() as u64,
        "{bar:30} {pos}/{len} logs {elapsed} (eta {eta}) {msg}",
    );
    let started = Instant::now();
    // Logs run side by side (reading one is sequential); each log's
    // registrations are parallel too. The output is in the given order.
    let results: Vec<(Result<Episode, String>, f64)> = jobs
        .par_iter()
        .map(|(log, exclude)| {
            let t = Instant::now();
            let cfg = PolicyConfig {
                exclude_source: exclude.clone(),
                ..cfg.clone()
            };
            let given = args.profile.as_ref().map(|_| &profile);
            let r = Profile::for_recording(given, log.as_ref())
                .map_err(|e| e.to_string())
                .and_then(|(profile, _)| {
                    let profile = profile.segmenting(args.segment.as_deref().and_then(|s| s.parse().ok()));
                    infer_log(log.as_ref(), &profile, &bank, &cfg, args.task.as_deref())
                });
            bar.inc(1);
            (r, t.elapsed().as_secs_f64())
        })
        .collect();
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();

    let mut rows: Vec<PredictionRecord> = Vec::new();
    let mut table: BTreeMap<String, BTreeMap<mp_library::Phase, Tally>> = BTreeMap::new();
    let mut times: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut ok_logs = 0;
    let mut failures = Vec::new();
    for ((log, _), (result, secs)) in jobs.iter().zip(&results) {
        let ep = match result {
            Err(e) => {
                let why = e.to_string();
                let why = mp_library::report::cause(log, &why);
                println!("{log}: error: {why}");
                failures.push(format!("{log}: {why}"));
                continue;
            }
            Ok(ep) => ep,
        };
        // A log with no action at all (every part out of view, say) was
        // not inferred, whatever was read: its refusals are still written.
        let acted = ep.predictions.iter().any(|p| p.tcp.is_some());
        if acted {
            ok_logs += 1;
        } else {
            let why = ep
                .predictions
                .iter()
                .find_map(|p| p.error.clone())
                .unwrap_or_else(|| "no step to predict".into());
            println!("{log}: error: no action predicted ({why})");
            failures.push(format!("{log}: no action predicted ({why})"));
        }
        times.entry(ep.task.clone()).or_default().push(*secs);
        for p in &ep.predictions {
            let err = match (&p.tcp, p.expert) {
                (Some(tcp), Some(e)) => Some(pose_error(&e, tcp)),
                _ => None,
            };
            match (&p.tcp, &p.error) {
                (Some(tcp), _) => {
                    let t = tcp.translation.vector;
                    println!(
                        "{log} step {} {:8} tcp ({:+.3}, {:+.3}, {:+.3}) fitness {:.3}{}{}",
                        p.step,
                        p.phase,
                        t.x,
                        t.y,
                        t.z,
                        p.fitness,
                        p.choice.as_ref().map_or(String::new(), |c| format!(
                            "  instances {} onto {} (margin {:.2})",
                            c.object, c.placement, c.margin
                        )),
                        err.map_or(String::new(), |(te, re)| format!(
                            "  plain error {:.1} mm {:.1}°",
                            te * 1e3,
                            re
                        ))
                    );
                }
                (None, Some(e)) => println!("{log} step {} {:8} {e}", p.step, p.phase),
                (None, None) => {}
            }
            if let Some((te, re)) = err {
                let e = table
                    .entry(ep.task.clone())
                    .or_default()
                    .entry(p.phase)
                    .or_default();
                e.0 += (te <= args.tol_translation && re <= args.tol_rotation) as usize;
                e.1 += 1;
                e.2 += te;
                e.3 += re;
            }
            rows.push(p.record(log, &ep.task));
        }
        for w in &ep.warnings {
            println!("{log}: warning: {w}");
        }
    }
    if let Some(path) = &args.csv {
        write_csv(path, &rows).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(out) = &args.out {
        let path = match args.shard {
            Some(shard) => {
                let path = shard.file(out);
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
                }
                path
            }
            None => out.clone(),
        };
        mp_library::predictions::write(&path, &rows)?;
    }
    #[cfg(feature = "rerun")]
    record(
        args,
        &jobs,
        &results,
        &bank,
        gripper.as_ref(),
        &profile,
        cfg.registration.voxel,
    )?;
    #[cfg(not(feature = "rerun"))]
    let _ = gripper;

    if args.plain_table && !table.is_empty() {
        println!(
            "\nsuccess at {} cm / {}° against the expert's exact keyframe poses (not symmetry-aware: an object \
             turned about its own symmetry axis counts as a miss here; `mp-datasets score` judges symmetry-aware):",
            args.tol_translation * 100.0,
            args.tol_rotation
        );
        println!(
            "{:16} {:9} {:>9} {:>10} {:>9} {:>11}",
            "task", "phase", "success", "mean mm", "mean °", "s/episode"
        );
        for (task, phases) in &table {
            let t = &times[task];
            let per = t.iter().sum::<f64>() / t.len() as f64;
            for (phase, (ok, n, te, re)) in phases {
                println!(
                    "{task:16} {phase:9} {:>4}/{:<4} {:>10.1} {:>9.1} {:>11.2}",
                    ok,
                    n,
                    te / *n as f64 * 1e3,
                    re / *n as f64,
                    per
                );
            }
        }
    }
    println!(
        "\n{ok_logs} of {} logs inferred in {wall:.1} s ({:.2} s per log)",
        jobs.len(),
        wall / jobs.len().max(1) as f64
    );
    if !failures.is_empty() {
        println!("failed logs ({} of {}):", failures.len(), jobs.len());
        for f in &failures {
            println!("  {f}");
        }
    }
    // Any log that failed makes the run fail, after the rest were done.
    Ok(ok_logs == jobs.len())
}

#[cfg(feature = "rerun")]
fn record(
    args: &Args,
    jobs: &[(String, Option<String>)],
    results: &[(Result<Episode, String>, f64)],
    bank: &DemoBank,
    gripper: Option<&mp_library::PointCloud>,
    profile: &Profile,
    voxel: f64,
) -> anyhow::Result<()> {
    use mp_viz::{CandidateView, EpisodeView, PhaseView, Sink, StepView};
    let sink = match (&args.rerun, args.spawn, &args.connect) {
        (Some(p), _, _) => Sink::File(p.clone()),
        (None, true, _) => Sink::Spawn,
        (None, false, Some(u)) => Sink::Connect(u.clone()),
        (None, false, None) => return Ok(()),
    };
    let rec = mp_viz::open("matchpolicy inference", &sink)?;
    let mut tick = 0;
    let mut cameras = std::collections::BTreeSet::new();
    for (i, ((log, _), (result, _))) in jobs.iter().zip(results).enumerate() {
        // The frames are read again, one log at a time, rather than kept
        // from inference for the whole batch.
        let given = args.profile.as_ref().map(|_| profile);
        let frames = match result {
            Ok(_) => Profile::for_recording(given, log.as_ref())
                .map_err(|e| e.to_string())
                .and_then(|(p, _)| {
                    let p = p.segmenting(args.segment.as_deref().and_then(|s| s.parse().ok()));
                    mp_cli::observation_frames(log.as_ref(), &p, voxel)
                }),
            Err(e) => Err(e.clone()),
        };
        let (mut frames, labels) = match frames {
            Ok((f, l)) => (f, Some(l)),
            Err(_) => (Vec::new(), None),
        };
        // Without masks, each step's instances drawn back on its cameras'
        // images, tinted as their points are.
        let mut labels = labels;
        if let Ok(ep) = result {
            for s in &ep.segmented {
                let Some(f) = (s.step as usize).checked_sub(1).and_then(|k| frames.get_mut(k)) else {
                    continue;
                };
                mp_ingest::clouds::label_frames(f, &s.instances, 1.5 * voxel);
                let names = labels.get_or_insert_with(Default::default);
                for &id in s.instances.keys() {
                    names.entry(id).or_insert_with(|| format!("instance {id}"));
                }
            }
        }
        for f in frames.iter().flatten() {
            cameras.insert(mp_viz::library::slug(&f.camera));
        }
        let view = match result {
            Err(e) => EpisodeView {
                name: log,
                task: "",
                steps: Vec::new(),
                error: Some(e),
                warnings: &[],
                labels: None,
            },
            Ok(ep) => {
                let mut steps: Vec<StepView> = Vec::new();
                for p in &ep.predictions {
                    if steps.last().is_none_or(|s| s.step != p.step) {
                        let scene = ep.scenes.iter().find(|s| s.step == p.step);
                        let cams = (p.step as usize)
                            .checked_sub(1)
                            .and_then(|k| frames.get(k))
                            .map(|f| mp_cli::recording::camera_views(f))
                            .unwrap_or_default();
                        let segmented =
                            ep.segmented
                                .iter()
                                .find(|s| s.step == p.step)
                                .map(|s| mp_viz::Segmented {
                                    instances: &s.instances,
                                    table: &s.table,
                                    gripper: &s.gripper,
                                    choice: p.choice.as_ref().map(|c| (c.object, c.placement, c.margin)),
                                });
                        steps.push(StepView {
                            step: p.step,
                            object: scene.map(|s| (s.object.0.as_str(), &s.object.1)),
                            placement: scene.map(|s| (s.placement.0.as_str(), &s.placement.1)),
                            phases: Vec::new(),
                            cameras: cams,
                            segmented,
                        });
                    }
                    let demo = p
                        .demo_index
                        .and_then(|i| bank.by_key.get(&p.key).and_then(|d| d.get(i)))
                        .map(|d| &d.sample);
                    if let Some(s) = steps.last_mut() {
                        s.phases.push(PhaseView {
                            phase: p.phase,
                            key: &p.key,
                            demo,
                            t_a: p.t_a,
                            t_b: p.t_b,
                            tcp: p.tcp,
                            expert: p.expert,
                            fitness: p.fitness,
                            candidates: p
                                .candidates
                                .iter()
                                .map(|c| CandidateView {
                                    demo: c.demo.as_str(),
                                    fitness: c.fitness,
                                    cost: c.score,
                                })
                                .collect(),
                            message: p.error.as_deref(),
                        });
                    }
                }
                EpisodeView {
                    name: log,
                    task: &ep.task,
                    steps,
                    error: None,
                    warnings: &ep.warnings,
                    labels: labels.as_ref(),
                }
            }
        };
        tick = mp_viz::log_episode(&rec, i, &view, gripper, tick)?;
    }
    let layout = mp_viz::Layout::Inference {
        cameras: cameras.into_iter().collect(),
    };
    mp_viz::finish(&rec, "the Rerun recording", &layout)?;
    if let Some(p) = &args.rerun {
        println!(
            "recording: {} (open it with `rerun {}`)",
            p.display(),
            p.display()
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(true) => ExitCode::SUCCESS,
        // Some inputs failed, after the rest were done.
        Ok(false) => ExitCode::from(2),
        Err(e) => {
            eprintln!("mp-infer: {}", mp_library::report::one_line(e.chain()));
            ExitCode::from(1)
        }
    }
}
