//! The registration pipeline: features → correspondences → RANSAC → ICP,
//! with the multi-start fallback, as one function.

use std::collections::BTreeMap;
use std::time::Instant;

use mp_library::{PointCloud, Pose};

use super::correspondence::match_features;
use super::evaluate::{Fit, evaluate_colored};
use super::icp::icp_level_tracked;
use super::multistart::multistart;
use super::prepared::PreparedCloud;
use super::ransac::{RansacConfig, ransac};
use super::{Registration, RegistrationConfig, RegistrationError, check_voxel};

/// Registers `source` onto `target`: the returned transform maps source
/// points onto the target. Clouds may be raw (any density); they are
/// validated, downsampled and given normals here.
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    config: &RegistrationConfig,
    seed: u64,
) -> Result<Registration, RegistrationError> {
    check_voxel(config.voxel)?;
    let s = PreparedCloud::new(source, config.voxel, &config.normals, None, "source")?;
    let t = PreparedCloud::new(target, config.voxel, &config.normals, None, "target")?;
    Ok(register_prepared(&s, &t, config, seed))
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// A level with fewer source points than this is skipped: its normals
/// and color gradients span the whole object and mislead more than help.
const MIN_LEVEL_POINTS: usize = 60;

/// Runs ICP down the pyramid from `init`. A level whose result has a lower
/// fitness (at that level) than its start is undone.
fn refine(src: &PreparedCloud, tgt: &PreparedCloud, init: &Pose, cfg: &RegistrationConfig) -> (Pose, usize) {
    let mut pose = *init;
    let mut iterations = 0;
    for k in 0..3 {
        // The finest level moves the base-voxel source against the denser
        // target: precision comes from the target's surface, and the
        // source's nearest-neighbour queries (most of ICP's time) stay 4×
        // fewer.
        let (sl, tl) = (src.level(k.min(1)), tgt.level(k));
        if sl.points().len() < MIN_LEVEL_POINTS || tl.points().len() < MIN_LEVEL_POINTS {
            continue;
        }
        let d = cfg.icp.max_correspondence_distance[k];
        let r = icp_level_tracked(
            &sl.as_source(),
            &tl.as_target(d),
            &pose,
            d,
            cfg.icp.max_iterations[k],
            &cfg.icp,
        );
        iterations += r.iterations;
        if r.end_fitness >= r.start_fitness - 0.01 {
            pose = r.pose;
        }
    }
    (pose, iterations)
}

/// Whether a refined (color-aware score, geometric fit) replaces the one it
/// started from. Refinement is a local move, so geometry decides (fitness,
/// then RMSE, which sees sub-voxel gains), unless the colors clearly
/// improved at no cost in fitness: sliding a mug about its own axis or a
/// plane along itself changes no distance, only the print lines up.
fn refinement_kept(before: &(Fit, Fit), after: &(Fit, Fit)) -> bool {
    let ((c0, g0), (c1, g1)) = (before, after);
    if c1.fitness > c0.fitness + 0.01 {
        g1.fitness >= g0.fitness - 0.01
    } else {
        !g0.better_than(g1)
    }
}

/// Distinct RANSAC guesses refined per pair in [`register_seeds`].
const REFINED_PER_PAIR: usize = 2;

/// [`register`] on clouds prepared beforehand (and possibly shared with
/// other registrations). Both must have been prepared with `config.voxel`.
pub fn register_prepared(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    cfg: &RegistrationConfig,
    seed: u64,
) -> Registration {
    register_seeds(src, tgt, cfg, &[seed])
}

/// The best of several RANSAC seeds on one pair, as Match Policy runs
/// "several seeds per demo". What does not depend on the seed (features,
/// correspondences, the multi-start grid) is computed once, so `S` seeds
/// cost far less than `S` calls of [`register_prepared`]; with one seed
/// the two are the same. Seeds are tried in order and ties keep the
/// earlier one, so the result does not depend on the thread count.
pub fn register_seeds(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    cfg: &RegistrationConfig,
    seeds: &[u64],
) -> Registration {
    let total = Instant::now();
    let mut timings = BTreeMap::new();

    let t = Instant::now();
    // The two clouds are independent until matching: prepare them side by
    // side (each preparation is itself parallel, but not wide enough to
    // fill the cores on small clouds).
    let (sb, tb) = rayon::join(|| src.level(1), || tgt.level(1));
    let small = sb.points().len().min(tb.points().len()) < cfg.fine_features_below;
    let fine = small
        && src.level(2).points().len() * 2 > sb.points().len() * 3
        && tgt.level(2).points().len() * 2 > tb.points().len() * 3;
    let k = if fine { 2 } else { 1 };
    let (sf, tf) = (src.level(k), tgt.level(k));
    timings.insert("downsample_normals", ms(t));

    let t = Instant::now();
    let (fs, ft) = rayon::join(
        || sf.features(&cfg.fpfh, cfg.voxel),
        || tf.features(&cfg.fpfh, cfg.voxel),
    );
    timings.insert("fpfh", ms(t));

    let t = Instant::now();
    let corres = match_features(fs, ft, &cfg.correspondence);
    timings.insert("correspondences", ms(t));

    // Candidates are judged against the finest target level: at the base
    // voxel the RMSE is dominated by quantisation and cannot see a
    // sub-voxel improvement.
    let max_d = cfg.ransac.max_correspondence_distance;
    // Choices are made on a color-aware score (an inlier must also match
    // the target's intensity), which separates a textured object from its
    // geometric mirror images; the reported fitness stays geometric.
    let (sj, tj) = (src.level(1), tgt.level(2));
    let judge = |p: &Pose| {
        evaluate_colored(
            sj.points(),
            sj.intensity.as_deref(),
            &tj.tree,
            tj.intensity.as_deref(),
            p,
            max_d,
            cfg.color_tolerance,
        )
    };
    type Candidate = (Pose, (Fit, Fit), &'static str);
    let keep_better = |best: &mut Option<Candidate>, c: Candidate| {
        if best.as_ref().is_none_or(|b| c.1.0.better_than(&b.1.0)) {
            *best = Some(c);
        }
    };

    let scale = sf.voxel / cfg.voxel;
    let rcfg = RansacConfig {
        max_correspondence_distance: cfg.ransac.max_correspondence_distance * scale,
        ..cfg.ransac.clone()
    };
    let mut best: Option<Candidate> = None;
    let (mut ransac_iterations, mut icp_iterations) = (0, 0);
    let t = Instant::now();
    let mut globals: Vec<(Pose, (Fit, Fit))> = Vec::new();
    for &seed in seeds {
        if let Some(g) = ransac(sf.points(), tf.points(), &tf.tree, &corres, &rcfg, seed) {
            ransac_iterations += g.iterations;
            globals.push((g.pose, judge(&g.pose)));
        }
    }
    let ransac_ms = ms(t);
    // Seeds mostly agree: refine the best-scoring guess of each distinct
    // pose only (at most `REFINED_PER_PAIR`), since refining a guess a
    // voxel away from one already refined lands in the same place.
    let t = Instant::now();
    let mut order: Vec<usize> = (0..globals.len()).collect();
    order.sort_by(|&a, &b| {
        let (fa, fb) = (&globals[a].1.0, &globals[b].1.0);
        if fb.better_than(fa) {
            std::cmp::Ordering::Greater
        } else if fa.better_than(fb) {
            std::cmp::Ordering::Less
        } else {
            a.cmp(&b)
        }
    });
    let mut refined: Vec<Pose> = Vec::new();
    for i in order {
        let (p0, f0) = globals[i];
        let mut cand = (p0, f0, "ransac");
        let near = refined.iter().any(|r| {
            let d = r.inverse() * p0;
            d.translation.vector.norm() < 2.0 * cfg.voxel && d.rotation.angle() < 3f64.to_radians()
        });
        if cfg.refine && !near && refined.len() < REFINED_PER_PAIR {
            refined.push(p0);
            let (p1, it) = refine(src, tgt, &p0, cfg);
            icp_iterations += it;
            let f1 = judge(&p1);
            if refinement_kept(&cand.1, &f1) {
                cand = (p1, f1, "ransac+icp");
            }
        }
        keep_better(&mut best, cand);
    }
    let icp_ms = ms(t);
    timings.insert("ransac", ransac_ms);
    timings.insert("icp", icp_ms);

    let t = Instant::now();
    // Weak: the shape does not fit, or it fits but the print does not (a
    // near-symmetric object registered to its mirror image).
    let weak = best.as_ref().is_none_or(|b| {
        let (color, geometry) = b.1;
        geometry.fitness < cfg.multistart.below_fitness || color.fitness < 0.9 * geometry.fitness
    });
    let candidates = if weak || sb.points().len() < cfg.multistart.small_points {
        multistart(src, tgt, &cfg.icp, &cfg.multistart, max_d)
    } else {
        Vec::new()
    };
    let chosen = candidates
        .iter()
        .map(|(p, _)| (*p, judge(p)))
        .reduce(|a, b| if b.1.0.better_than(&a.1.0) { b } else { a });
    if let Some((pm, fm)) = chosen {
        let mut cand = (pm, fm, "multistart");
        if cfg.refine {
            let (p1, it) = refine(src, tgt, &pm, cfg);
            icp_iterations += it;
            let f1 = judge(&p1);
            if refinement_kept(&fm, &f1) {
                cand = (p1, f1, "multistart+icp");
            }
        }
        keep_better(&mut best, cand);
    }
    timings.insert("multistart", ms(t));
    timings.insert("total", ms(total));

    let (transform, (_, fit), strategy) =
        best.unwrap_or((Pose::identity(), judge(&Pose::identity()), "none"));
    Registration {
        // Back from the clouds' stored frames to the caller's.
        transform: tgt.frame() * transform * src.frame().inverse(),
        fitness: fit.fitness,
        inlier_rmse: fit.inlier_rmse,
        ransac_iterations,
        icp_iterations,
        strategy,
        timings_ms: timings,
    }
}
