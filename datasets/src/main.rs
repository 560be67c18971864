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
    /// List the procedural shapes.
    List,
    /// Write the registration benchmark set: PLY pairs (full model as
    /// target, a noisy partial view moved by a random pose as source) and a
    /// pairs.json manifest with the true source→target transforms.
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
            for s in mp_datasets::shape_names() {
                let m = mp_datasets::shape(s).context("shape list out of sync")?;
                println!("{s:10} {:6.1} cm² of surface", m.area() * 1e4);
            }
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
