//! `registration-bench`: the engine over a fixed set of PLY pairs, with
//! symmetry-aware success per object and per-stage times.
//!
//! Reads either pair format (see `mp_infer::pair_set`): the project's own
//! (`mp-datasets registration-pairs`) or the foreign development set's
//! (`../shared/pairs-dev`). `--results` writes the transforms in
//! `score_pairs.py`'s input format; `--score` judges another engine's
//! results file with the same scorer, which is how
//! `infer/bench/open3d_compare.sh` puts Open3D beside us. Each miss is
//! told apart as a search miss or a score miss (see `Miss`), which says
//! whether robustness work should search harder or score better.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use mp_infer::pair_set::{Pair, read_pair_set};
use mp_infer::registration::{Matcher, PreparedCloud, RegistrationConfig, TurnTest, ranking_cost, register};
use mp_library::Pose;
use mp_library::pose::{from_row_major, to_row_major};

#[derive(Clone, Copy, ValueEnum)]
enum MatcherArg {
    Brute,
    Kdtree,
}

/// Runs the registration engine on every pair of a pairs.json manifest and
/// reports symmetry-aware success (at 5°/5 mm, 2°/2 mm and a threshold of
/// your own) per object and overall, and the time of each stage.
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
    /// Register the clouds without their colors (geometry only).
    #[arg(long)]
    no_color: bool,
    /// Override the candidate score's cap, metres (default 2.5·voxel).
    #[arg(long)]
    score_cap: Option<f64>,
    /// Override the cap of the score's target-to-source direction, metres.
    #[arg(long)]
    score_cap_target: Option<f64>,
    /// Both clouds of every pair rest on a table in a z-up world (as the
    /// policy assumes, see `RegistrationConfig::up`): add the ring of
    /// starts about the vertical and prefer upright poses.
    #[arg(long)]
    upright: bool,
    /// Look again at rivals a far turn away, judged on the points the two
    /// poses disagree on, as the policy registers its objects (see
    /// `TurnTest`).
    #[arg(long)]
    turns: bool,
    /// Override how far the last refinement's scale may move from 1.
    #[arg(long)]
    max_scale_change: Option<f64>,
    /// The same where the source is seen from several sides (default 0.05)
    #[arg(long)]
    max_scale_change_surrounded: Option<f64>,
    /// Only pairs whose id or object contains this.
    #[arg(long)]
    only: Option<String>,
    /// A third success column: rotation error below this many degrees...
    #[arg(long, default_value_t = 1.0)]
    max_rotation_deg: f64,
    /// ...and translation error below this many metres.
    #[arg(long, default_value_t = 0.002)]
    max_translation: f64,
    /// Write the transforms as score_pairs.py reads them
    /// (`{"results": [{"id", "T", "ms"}]}`).
    #[arg(long)]
    results: Option<PathBuf>,
    /// Do not register: score this results file (another engine's, in
    /// score_pairs.py's format) against the pairs.
    #[arg(long)]
    score: Option<PathBuf>,
    /// Print one JSON object per pair and a summary object.
    #[arg(long)]
    json: bool,
}

struct Row {
    object: String,
    rot_deg: f64,
    trans_m: f64,
    ms: f64,
}

/// A pair missed at 2°/2 mm, and the engine's ranking cost (metres, see
/// `ranking_cost`) at the answer and at the closest right one. With
/// `--score`, the answer is the other engine's, judged by our score.
struct Miss {
    id: String,
    object: String,
    answer: f64,
    truth: f64,
}

impl Miss {
    /// The search missed the truth (it ranks better than the answer; the
    /// last refinements, which accept up to 0.1 voxel of cost, count as
    /// search here), or the score cannot see it (it ranks the answer
    /// better).
    fn kind(&self) -> &'static str {
        if self.search() { "search" } else { "score" }
    }

    fn search(&self) -> bool {
        self.truth < self.answer
    }
}

/// The ranking cost of the answer and of the closest right answer.
fn miss_costs(
    p: &Pair,
    source: &mp_library::PointCloud,
    target: &mp_library::PointCloud,
    answer: &Pose,
    cfg: &RegistrationConfig,
) -> anyhow::Result<(f64, f64)> {
    let s = PreparedCloud::new(source, cfg.voxel, &cfg.normals, None, "source")
        .with_context(|| format!("pair {}", p.id))?;
    let t = PreparedCloud::new(target, cfg.voxel, &cfg.normals, None, "target")
        .with_context(|| format!("pair {}", p.id))?;
    let Some((truth, ..)) = p.closest(answer, &source.centroid()) else {
        anyhow::bail!("pair {}: no right answer to compare with", p.id);
    };
    Ok((
        ranking_cost(&s, &t, answer, cfg),
        ranking_cost(&s, &t, truth, cfg),
    ))
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn rate(rows: &[&Row], deg: f64, m: f64) -> f64 {
    let ok = rows.iter().filter(|r| r.rot_deg < deg && r.trans_m < m).count();
    100.0 * ok as f64 / rows.len().max(1) as f64
}

fn summary(rows: &[&Row], args: &Args) -> serde_json::Value {
    serde_json::json!({
        "pairs": rows.len(),
        "success_5deg_5mm": rate(rows, 5.0, 0.005),
        "success_2deg_2mm": rate(rows, 2.0, 0.002),
        "success_custom": rate(rows, args.max_rotation_deg, args.max_translation),
        "median_ms": median(rows.iter().map(|r| r.ms).collect()),
        "median_rot_deg": median(rows.iter().map(|r| r.rot_deg).collect()),
        "median_trans_mm": median(rows.iter().map(|r| r.trans_m * 1e3).collect()),
    })
}

/// Another engine's transforms, by pair id.
fn read_results(path: &PathBuf) -> anyhow::Result<BTreeMap<String, (Pose, f64)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let mut out = BTreeMap::new();
    for r in v["results"].as_array().into_iter().flatten() {
        let id = r["id"].as_str().unwrap_or_default().to_owned();
        let flat: Vec<f64> = r["T"]
            .as_array()
            .into_iter()
            .flatten()
            .flat_map(|row| row.as_array().into_iter().flatten().filter_map(|x| x.as_f64()))
            .collect();
        let arr: [f64; 16] = flat
            .try_into()
            .map_err(|_| anyhow::anyhow!("{}: pair {id}: T is not 4x4", path.display()))?;
        out.insert(id, (from_row_major(&arr), r["ms"].as_f64().unwrap_or(f64::NAN)));
    }
    Ok(out)
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if let Some(n) = args.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global()?;
    }
    let pairs: Vec<Pair> = read_pair_set(&args.pairs)?
        .into_iter()
        .filter(|p| {
            args.only
                .as_ref()
                .is_none_or(|s| p.id.contains(s) || p.object.contains(s))
        })
        .collect();
    let theirs = args.score.as_ref().map(read_results).transpose()?;
    let mut cfg = RegistrationConfig::for_voxel(args.voxel);
    if let Some(c) = args.score_cap {
        cfg.score_cap = c;
    }
    if let Some(c) = args.max_scale_change {
        cfg.symmetric.max_scale_change = c;
    }
    if let Some(c) = args.max_scale_change_surrounded {
        cfg.symmetric.max_scale_change_surrounded = c;
    }
    if let Some(c) = args.score_cap_target {
        cfg.score_cap_target = c;
    }
    if args.upright {
        cfg.up = Some([0.0, 0.0, 1.0]);
    }
    if args.turns {
        cfg.turns = Some(TurnTest::default());
    }
    cfg.correspondence.matcher = match args.matcher {
        MatcherArg::Brute => Matcher::BruteForce,
        MatcherArg::Kdtree => Matcher::KdTree,
    };
    let mut stages: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    let mut rows = Vec::new();
    let mut results = Vec::new();
    let mut misses: Vec<Miss> = Vec::new();
    if !args.json {
        println!(
            "{:24} {:>5} {:>8} {:>9} {:>8} {:>8} {:16}",
            "pair", "n", "rot°", "trans mm", "fitness", "ms", "strategy"
        );
    }
    for p in &pairs {
        let (mut source, mut target) = p.load()?;
        if args.no_color {
            source.colors = None;
            target.colors = None;
        }
        let (transform, ms, fitness, strategy) = match &theirs {
            Some(t) => {
                let (pose, ms) = t.get(&p.id).copied().unwrap_or((Pose::identity(), f64::NAN));
                (pose, ms, f64::NAN, "-".to_owned())
            }
            None => {
                let r =
                    register(&source, &target, &cfg, args.seed).with_context(|| format!("pair {}", p.id))?;
                for (k, v) in &r.timings_ms {
                    stages.entry(k).or_default().push(*v);
                }
                let ms = r.timings_ms.get("total").copied().unwrap_or(f64::NAN);
                (r.transform, ms, r.fitness, r.strategy.to_string())
            }
        };
        let (rot_deg, trans_m) = p.error(&transform, &source.centroid());
        let ok5 = rot_deg < 5.0 && trans_m < 0.005;
        let ok2 = rot_deg < 2.0 && trans_m < 0.002;
        let miss = if ok2 {
            None
        } else {
            let (answer, truth) = miss_costs(p, &source, &target, &transform, &cfg)?;
            Some(Miss {
                id: p.id.clone(),
                object: p.object.clone(),
                answer,
                truth,
            })
        };
        if args.json {
            println!(
                "{}",
                serde_json::json!({"pair": p.id, "object": p.object, "rotation_deg": rot_deg, "translation_m": trans_m,
                    "fitness": fitness, "ms": ms, "success_5deg_5mm": ok5, "success_2deg_2mm": ok2, "strategy": strategy,
                    "miss": miss.as_ref().map(|m| serde_json::json!({"kind": m.kind(), "cost": m.answer, "cost_at_truth": m.truth}))})
            );
        } else {
            println!(
                "{:24} {:5} {:8.3} {:9.3} {:8.4} {:8.1} {:16}{}",
                p.id,
                source.len(),
                rot_deg,
                trans_m * 1e3,
                fitness,
                ms,
                strategy,
                if ok5 {
                    if ok2 { "" } else { "  (5/5 only)" }
                } else {
                    "  FAIL"
                }
            );
        }
        let m = to_row_major(&transform);
        results.push(serde_json::json!({"id": p.id, "T": m.chunks(4).collect::<Vec<_>>(), "ms": ms}));
        rows.push(Row {
            object: p.object.clone(),
            rot_deg,
            trans_m,
            ms,
        });
        misses.extend(miss);
    }
    if let Some(path) = &args.results {
        let text = serde_json::to_string(&serde_json::json!({"results": results}))?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    let mut by_object: BTreeMap<&str, Vec<&Row>> = BTreeMap::new();
    for r in &rows {
        by_object.entry(&r.object).or_default().push(r);
    }
    let all: Vec<&Row> = rows.iter().collect();
    let overall = summary(&all, &args);
    let stage_median: BTreeMap<&str, f64> = stages.iter().map(|(k, v)| (*k, median(v.clone()))).collect();
    let stage_mean: BTreeMap<&str, f64> = stages
        .iter()
        .map(|(k, v)| (*k, v.iter().sum::<f64>() / v.len().max(1) as f64))
        .collect();
    if args.json {
        let objects: BTreeMap<&str, serde_json::Value> =
            by_object.iter().map(|(k, v)| (*k, summary(v, &args))).collect();
        println!(
            "{}",
            serde_json::json!({"summary": {"overall": overall, "objects": objects,
                "median_stage_ms": stage_median, "mean_stage_ms": stage_mean,
                "threads": rayon::current_num_threads()}})
        );
        return Ok(());
    }
    let custom = format!("{}°/{}mm", args.max_rotation_deg, args.max_translation * 1e3);
    println!(
        "\n{:28} {:>4} {:>8} {:>8} {:>10} {:>8} {:>8} {:>8}",
        "object", "n", "5°/5mm", "2°/2mm", custom, "med ms", "med °", "med mm"
    );
    let line = |name: &str, s: &serde_json::Value| {
        println!(
            "{:28} {:4} {:7.1}% {:7.1}% {:9.1}% {:8.1} {:8.2} {:8.2}",
            name,
            s["pairs"].as_u64().unwrap_or(0),
            s["success_5deg_5mm"].as_f64().unwrap_or(f64::NAN),
            s["success_2deg_2mm"].as_f64().unwrap_or(f64::NAN),
            s["success_custom"].as_f64().unwrap_or(f64::NAN),
            s["median_ms"].as_f64().unwrap_or(f64::NAN),
            s["median_rot_deg"].as_f64().unwrap_or(f64::NAN),
            s["median_trans_mm"].as_f64().unwrap_or(f64::NAN),
        )
    };
    for (k, v) in &by_object {
        line(k, &summary(v, &args));
    }
    line("overall", &overall);
    if !misses.is_empty() {
        let search = misses.iter().filter(|m| m.search()).count();
        println!(
            "\nmisses at 2°/2 mm, and what the engine ranks them by (`ranking_cost`, mm) at the answer and at the closest right one:"
        );
        println!(
            "  {search} \"search\" (the truth ranks better: the search missed it), {} \"score\" (the answer ranks better: the score cannot tell)",
            misses.len() - search
        );
        println!(
            "  {:8} {:28} {:>10} {:>10}  kind",
            "pair", "object", "answer", "truth"
        );
        for m in &misses {
            println!(
                "  {:8} {:28} {:10.3} {:10.3}  {}",
                m.id,
                m.object,
                m.answer * 1e3,
                m.truth * 1e3,
                m.kind()
            );
        }
    }
    if !stages.is_empty() {
        println!("\nper pair on {} threads (ms):", rayon::current_num_threads());
        println!("  {:20} {:>9} {:>9}", "stage", "median", "mean");
        for (k, v) in &stage_median {
            println!("  {k:20} {v:9.2} {:9.2}", stage_mean[k]);
        }
    }
    Ok(())
}
