//! `registration-bench`: the engine over a fixed set of PLY pairs, with
//! per-stage times and success rates.
//!
//! The pairs come from `mp-datasets registration-pairs` (or any directory
//! with the same `pairs.json` manifest); `infer/bench/open3d_compare.sh` runs
//! Open3D on the same directory and prints both side by side.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use mp_infer::registration::{Matcher, RegistrationConfig, register};
use mp_library::ply::read_ply;
use mp_library::pose::pose_error;
use serde::Deserialize;

#[derive(Clone, Copy, ValueEnum)]
enum MatcherArg {
    Brute,
    Kdtree,
}

/// Runs the registration engine on every pair of a pairs.json manifest and
/// reports accuracy (rotation/translation error against the truth) and time.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Directory holding pairs.json and the PLY files.
    pairs: PathBuf,
    #[arg(long, default_value_t = 0.004)]
    voxel: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Feature matcher (to compare brute force with a 33-D k-d tree).
    #[arg(long, value_enum, default_value = "brute")]
    matcher: MatcherArg,
    /// Rayon threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Success: rotation error below this many degrees...
    #[arg(long, default_value_t = 1.0)]
    max_rotation_deg: f64,
    /// ...and translation error below this many metres.
    #[arg(long, default_value_t = 0.002)]
    max_translation: f64,
    /// Print one JSON object per pair and a summary object.
    #[arg(long)]
    json: bool,
}

#[derive(Deserialize)]
struct Entry {
    name: String,
    source: String,
    target: String,
    transform: Vec<Vec<f64>>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if let Some(n) = args.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global()?;
    }
    let manifest_path = args.pairs.join("pairs.json");
    let text = std::fs::read_to_string(&manifest_path)
        .with_context(|| format!("reading {}", manifest_path.display()))?;
    let entries: Vec<Entry> =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", manifest_path.display()))?;
    let mut cfg = RegistrationConfig::for_voxel(args.voxel);
    cfg.correspondence.matcher = match args.matcher {
        MatcherArg::Brute => Matcher::BruteForce,
        MatcherArg::Kdtree => Matcher::KdTree,
    };
    let mut stage_sum: BTreeMap<&'static str, f64> = BTreeMap::new();
    let (mut ok, mut n) = (0usize, 0usize);
    let started = Instant::now();
    if !args.json {
        println!(
            "{:18} {:>8} {:>9} {:>8} {:>9} {:16}",
            "pair", "rot°", "trans mm", "fitness", "ms", "strategy"
        );
    }
    for e in &entries {
        let source = read_ply(args.pairs.join(&e.source))?;
        let target = read_ply(args.pairs.join(&e.target))?;
        let flat: Vec<f64> = e.transform.iter().flatten().copied().collect();
        let arr: [f64; 16] = flat
            .try_into()
            .map_err(|_| anyhow::anyhow!("{}: transform is not 4x4", e.name))?;
        let truth = mp_library::pose::from_row_major(&arr);
        let r = register(&source, &target, &cfg, args.seed).with_context(|| format!("pair {}", e.name))?;
        // Error of the composed motion, measured in the target's frame, so
        // that it does not grow with the distance to the origin.
        let (te, re) = pose_error(&(truth * r.transform.inverse()), &mp_library::Pose::identity());
        let success = re < args.max_rotation_deg && te < args.max_translation;
        ok += success as usize;
        n += 1;
        for (k, v) in &r.timings_ms {
            *stage_sum.entry(k).or_default() += v;
        }
        let total = r.timings_ms.get("total").copied().unwrap_or(0.0);
        if args.json {
            println!(
                "{}",
                serde_json::json!({"pair": e.name, "rotation_deg": re, "translation_m": te, "fitness": r.fitness,
                    "success": success, "strategy": r.strategy, "timings_ms": r.timings_ms})
            );
        } else {
            println!(
                "{:18} {:8.3} {:9.3} {:8.4} {:9.1} {:16}{}",
                e.name,
                re,
                te * 1e3,
                r.fitness,
                total,
                r.strategy,
                if success { "" } else { "  FAIL" }
            );
        }
    }
    let wall = started.elapsed().as_secs_f64();
    let mean: BTreeMap<&str, f64> = stage_sum.iter().map(|(k, v)| (*k, v / n.max(1) as f64)).collect();
    if args.json {
        println!(
            "{}",
            serde_json::json!({"summary": {"pairs": n, "success": ok, "success_rate": ok as f64 / n.max(1) as f64,
                "wall_s": wall, "mean_stage_ms": mean, "threads": rayon::current_num_threads()}})
        );
    } else {
        println!(
            "\n{ok}/{n} succeeded ({:.1} %) at < {}° and < {} mm; {:.2} s wall on {} threads",
            100.0 * ok as f64 / n.max(1) as f64,
            args.max_rotation_deg,
            args.max_translation * 1e3,
            wall,
            rayon::current_num_threads()
        );
        println!("mean per pair (ms):");
        for (k, v) in &mean {
            println!("  {k:20} {v:9.2}");
        }
    }
    Ok(())
}
