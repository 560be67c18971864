//! `mp-register`: try the registration engine on any two PLY clouds.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use mp_infer::registration::{RegistrationConfig, register};
use mp_library::ply::read_ply;
use mp_library::pose::to_row_major;

/// Registers SOURCE onto TARGET with FPFH + RANSAC + colored ICP and prints
/// the transform that maps source points onto the target, its fitness
/// (share of source points within 1.5 voxels of the target), inlier RMSE and
/// per-stage timings.
///
/// Clouds may be at any density; they are downsampled to the voxel size.
/// Colors (PLY red/green/blue) switch on colored ICP; without them the
/// refinement is point-to-plane.
///
/// Example: mp-register scan.ply model.ply --voxel 0.004 --json
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Cloud to move (PLY, ascii or binary).
    source: PathBuf,
    /// Cloud to align to (PLY).
    target: PathBuf,
    /// Voxel size in metres; every other parameter derives from it.
    #[arg(long, default_value_t = 0.004)]
    voxel: f64,
    /// RANSAC seed; the same seed gives the same result on any thread count.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let source = read_ply(&args.source).context("reading the source cloud")?;
    let target = read_ply(&args.target).context("reading the target cloud")?;
    let cfg = RegistrationConfig::for_voxel(args.voxel);
    let r = register(&source, &target, &cfg, args.seed).with_context(|| {
        format!(
            "registering {} onto {}",
            args.source.display(),
            args.target.display()
        )
    })?;
    let m = to_row_major(&r.transform);
    if args.json {
        let rows: Vec<Vec<f64>> = m.chunks(4).map(|c| c.to_vec()).collect();
        let out = serde_json::json!({
            "transform": rows,
            "fitness": r.fitness,
            "inlier_rmse": r.inlier_rmse,
            "score_m": r.score,
            "strategy": r.strategy.name(),
            "ransac_iterations": r.ransac_iterations,
            "icp_iterations": r.icp_iterations,
            "timings_ms": r.timings_ms,
        });
        println!("{out}");
    } else {
        println!("transform (source -> target):");
        for row in m.chunks(4) {
            println!(
                "  {:>12.8} {:>12.8} {:>12.8} {:>12.8}",
                row[0], row[1], row[2], row[3]
            );
        }
        println!("fitness      {:.4}", r.fitness);
        println!("inlier rmse  {:.6} m", r.inlier_rmse);
        println!(
            "score        {:.6} m (two-way truncated Chamfer; lower is better)",
            r.score
        );
        println!(
            "strategy     {} ({} RANSAC hypotheses, {} ICP iterations)",
            r.strategy, r.ransac_iterations, r.icp_iterations
        );
        println!("timings (ms):");
        for (k, v) in &r.timings_ms {
            println!("  {k:20} {v:9.2}");
        }
    }
    Ok(())
}
