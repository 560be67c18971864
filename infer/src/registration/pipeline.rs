//! The registration pipeline: features → correspondences → RANSAC → ICP,
//! with the multi-start fallback, as one function.

use std::collections::BTreeMap;
use std::time::Instant;

use mp_library::{PointCloud, Pose};
use nalgebra::Vector3;
use rayon::prelude::*;

use super::centre;
use super::correspondence::match_features;
use super::evaluate::{Sides, color_disagreement, evaluate, truncated_chamfer};
use super::icp::{IcpConfig, icp_level_tracked};
use super::multistart::{multistart, multistart_from, upright_grid};
use super::prepared::{Level, PreparedCloud};
use super::ransac::{RansacConfig, ransac};
use super::symmetric::{SymmetricConfig, refine_symmetric};
use super::{Registration, RegistrationConfig, RegistrationError, Strategy, TurnTest, check_voxel};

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
fn refine(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    init: &Pose,
    cfg: &RegistrationConfig,
    color: bool,
    axis: Option<[f64; 3]>,
) -> (Pose, usize) {
    let icp = IcpConfig {
        use_color: color && cfg.icp.use_color,
        axis,
        ..cfg.icp.clone()
    };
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
            &icp,
        );
        iterations += r.iterations;
        if r.end_fitness >= r.start_fitness - 0.01 {
            pose = r.pose;
        }
    }
    (pose, iterations)
}

/// A pose and its cost (two-way truncated Chamfer distance, metres).
#[derive(Clone, Copy)]
struct Candidate {
    pose: Pose,
    cost: f64,
    strategy: Strategy,
}

/// Whether the cloud is denser than the base voxel: its voxel/2 level
/// holds half as many points again (a cloud that arrives voxelised at the
/// base voxel has the same points at voxel/2).
fn dense(c: &PreparedCloud) -> bool {
    c.level(2).points().len() * 2 > c.level(1).points().len() * 3
}

/// The finest level that is finer than the base level.
fn finest(c: &PreparedCloud) -> &Level {
    c.level(if dense(c) { 2 } else { 1 })
}

/// The colored refinement may raise the score by this many voxels.
const COLOR_SLACK: f64 = 0.0;

/// The candidate with the lowest score plus `color_weight` times its
/// albedo disagreement (where both clouds carry a print): the turns of a
/// printed, geometrically symmetric part score alike on shape, and the
/// print tells them apart. The first of equals wins. `tilt` is the angle
/// a pose tips the vertical by (see `RegistrationConfig::up`; zero without
/// one): a
/// pose tipped past `UPRIGHT_TILT` loses to an upright one that scores
/// within `UPRIGHT_SLACK` of it: a part at rest is seldom tipped over
/// against its demo, and its symmetric turns (a cube's) fit alike.
fn choose(
    all: &[Candidate],
    cfg: &RegistrationConfig,
    color_off: &dyn Fn(&Pose) -> Option<f64>,
    tilt: &dyn Fn(&Pose) -> f64,
) -> Option<Candidate> {
    let total = |c: &Candidate| c.cost + cfg.color_weight * color_off(&c.pose).unwrap_or(0.0);
    let best_of = |keep: &dyn Fn(&Candidate, f64) -> bool| {
        let mut best: Option<(Candidate, f64)> = None;
        for c in all {
            let t = total(c);
            if keep(c, t) && best.as_ref().is_none_or(|b| t < b.1) {
                best = Some((*c, t));
            }
        }
        best
    };
    let upright = |c: &Candidate| tilt(&c.pose) <= UPRIGHT_TILT.to_radians();
    let (b, bt) = best_of(&|_, _| true)?;
    if upright(&b) {
        return Some(b);
    }
    let u = best_of(&|c, t| t <= bt + UPRIGHT_SLACK * cfg.voxel && upright(c));
    Some(u.map_or(b, |u| u.0))
}

/// `pose` turned about the source's centre, by the least turn, until it
/// keeps the vertical (`up`: in the source's and the target's frames):
/// the levelling of a near-level pose ([`super::level::level`]), applied
/// to one tipped over.
fn stood_upright(pose: &Pose, up: &(Vector3<f64>, Vector3<f64>), src: &[[f32; 3]]) -> Pose {
    let c = centre(src);
    super::level::level(pose, &up.0, &up.1, &c)
}

/// Degrees a pose may tip the vertical by and still count as upright.
const UPRIGHT_TILT: f64 = 30.0;
/// Voxels of score an upright pose may cost more than a tipped one and
/// still win over it.
const UPRIGHT_SLACK: f64 = 0.25;

/// Normalised gray level by which a turned answer's print must agree
/// better than the answer's own to win over it: more than the width of
/// the range right poses' disagreement spreads over (0.03-0.06).
/// Measured: on the stereo rig without masks, a 2.5 cm block's quarter
/// turns differ by 0.03-0.04,
/// the colours its neighbours bleed onto it, and a turn on that evidence
/// lost a stack; the turns of the own benchmark's square socket, told
/// apart only by its texture, by 0.045-0.065; policy-dev's trays and
/// plates by 0.06-0.14. The socket's low end is at the margin: a turn
/// that misses it stays as the search left it, as before this stage.
const PRINT_MARGIN: f64 = 0.045;
/// Voxels of score a quarter turn of the answer may cost more than the
/// answer, as it is turned and before any refinement, to be refined.
const PRINT_TURN_START_SLACK: f64 = 1.0;
/// Voxels of score the refined turn may cost more than the answer and
/// still win on its print.
const PRINT_TURN_SLACK: f64 = 0.25;

/// A part whose shape is the same under quarter turns about the vertical
/// (a square socket, a box, a tray; a plate under any turn) fits alike
/// under each, and where the search brought only one of them to the
/// answer, the print was never asked about the others. Of the answer's
/// quarter turns (`best`, `up` in the source's stored frame, about the
/// source's centroid: for a one-sided view only near the part's axis, and
/// the slack below absorbs some of that) that score within
/// `PRINT_TURN_START_SLACK` as they stand and whose print already agrees
/// better, the best-agreeing is refined; it wins where the shape cannot
/// tell the two apart (see `decisive`) and the print agrees better by
/// `PRINT_MARGIN`. Returns the winner, if one, and the ICP iterations
/// spent.
#[allow(clippy::too_many_arguments)]
fn print_turn(
    sj: &Level,
    tj: &Level,
    cfg: &RegistrationConfig,
    up: &Vector3<f64>,
    best: &Finished,
    judge: &dyn Fn(&Pose) -> f64,
    color_off: &dyn Fn(&Pose) -> Option<f64>,
    refined: &dyn Fn(&Candidate) -> Finished,
) -> (Option<Finished>, usize) {
    let Some(before) = color_off(&best.pose) else {
        return (None, 0);
    };
    let turned = quarter_turns(sj.points(), up)
        .into_iter()
        .map(|turn| best.pose * turn)
        .map(|p| (p, judge(&p)))
        .filter(|(_, cost)| *cost <= best.cost + PRINT_TURN_START_SLACK * cfg.voxel)
        .filter_map(|(p, cost)| color_off(&p).map(|c| (p, cost, c)))
        .filter(|(.., c)| *c < before)
        .min_by(|a, b| a.2.total_cmp(&b.2));
    let Some((start, cost, _)) = turned else {
        return (None, 0);
    };
    let f = refined(&Candidate {
        pose: start,
        cost,
        strategy: best.strategy,
    });
    let wins = f.cost <= best.cost + PRINT_TURN_SLACK * cfg.voxel
        && decisive(sj, tj, &best.pose, &f.pose, cfg).is_none()
        && color_off(&f.pose).is_some_and(|after| after < before - PRINT_MARGIN);
    (wins.then_some(f), f.iterations)
}

/// The three quarter turns about the vertical `up` (in the source's
/// frame) through the source's centre, as source-to-source poses.
fn quarter_turns(src: &[[f32; 3]], up: &Vector3<f64>) -> [Pose; 3] {
    let centre = centre(src);
    let axis = nalgebra::Unit::new_normalize(*up);
    [1.0, 2.0, 3.0].map(|k| {
        let q = nalgebra::UnitQuaternion::from_axis_angle(&axis, k * std::f64::consts::FRAC_PI_2);
        Pose::from_parts(nalgebra::Translation3::from(centre - q * centre), q)
    })
}

/// The symmetric refinement is kept unless it raises the score by more
/// than this many voxels.
const SYMMETRIC_SLACK: f64 = 0.1;

/// Share of a large source's points that two seeds' poses must lay on
/// each other (within the RANSAC distance) for the seeds to agree though
/// their poses differ: the turns of a symmetric part (a plate about its
/// axis, seen face on) fit alike, and neither the rotation grid nor more
/// seeds can tell them apart by shape.
const SELF_COVER: f64 = 0.95;

/// Whether `turn` (source frame to source frame) lays the level's points
/// on themselves: a symmetry of what the source shows.
fn covers_itself(level: &Level, turn: &Pose, max_d: f64) -> bool {
    evaluate(level.points(), &level.tree, turn, max_d).fitness >= SELF_COVER
}

/// A pose's shape cost between two base levels (see `truncated_chamfer`).
fn shape_cost(sj: &Level, tj: &Level, pose: &Pose, cfg: &RegistrationConfig) -> f64 {
    shape_cost_of(sj.points(), sj, tj.points(), tj, pose, cfg)
}

/// The same cost over some of each level's points (see `decisive`),
/// against the whole other level.
fn shape_cost_of(
    source: &[[f32; 3]],
    sj: &Level,
    target: &[[f32; 3]],
    tj: &Level,
    pose: &Pose,
    cfg: &RegistrationConfig,
) -> f64 {
    fn seen(l: &Level) -> Option<&[[f32; 3]]> {
        l.has_view_hints().then(|| l.seen_normals())
    }
    truncated_chamfer(
        source,
        &sj.tree,
        target,
        &tj.tree,
        pose,
        cfg.score_cap,
        cfg.score_cap_target,
        cfg.score_unseen.map(|unseen| Sides {
            source: seen(sj),
            target: seen(tj),
            unseen,
        }),
    )
}

/// A pose's print disagreement between two base levels, where both carry
/// a print (see `color_disagreement`).
fn print_off(sj: &Level, tj: &Level, pose: &Pose, cfg: &RegistrationConfig) -> Option<f64> {
    let max_d = cfg.ransac.max_correspondence_distance;
    color_disagreement(sj.points(), sj.albedo(), &tj.tree, tj.albedo(), pose, max_d)
}

/// What the engine ranks a pose by (lower is better), for any pose in the
/// caller's frames: the shape cost plus `color_weight` times the print's
/// disagreement, as [`Registration::score`] and
/// [`Registration::color_disagreement`] report them for its answer. It
/// tells a miss's kind apart: where the truth costs less than the answer,
/// the search missed it; where it costs more, the score cannot see it.
pub fn ranking_cost(src: &PreparedCloud, tgt: &PreparedCloud, pose: &Pose, cfg: &RegistrationConfig) -> f64 {
    let (sj, tj) = (src.level(1), tgt.level(1));
    let local = tgt.frame().inverse() * pose * src.frame();
    shape_cost(sj, tj, &local, cfg) + cfg.color_weight * print_off(sj, tj, &local, cfg).unwrap_or(0.0)
}

/// The shape part of [`ranking_cost`] (what [`Registration::score`]
/// reports), for any pose in the caller's frames.
pub fn shape_score(src: &PreparedCloud, tgt: &PreparedCloud, pose: &Pose, cfg: &RegistrationConfig) -> f64 {
    let local = tgt.frame().inverse() * pose * src.frame();
    shape_cost(src.level(1), tgt.level(1), &local, cfg)
}

/// Distinct RANSAC guesses refined per pair in [`register_seeds`].
const REFINED_PER_PAIR: usize = 2;
/// Multi-start poses refined (they arrive refined at the base level).
const MULTISTART_REFINED: usize = 1;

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

/// Whether two poses put the source in the same place: within two voxels
/// and 3°.
fn near(a: &Pose, b: &Pose, voxel: f64) -> bool {
    let d = a.inverse() * b;
    d.translation.vector.norm() < 2.0 * voxel && d.rotation.angle() < 3f64.to_radians()
}

/// Candidates from one search, and its ICP iterations.
struct Found {
    candidates: Vec<Candidate>,
    icp_iterations: usize,
}

/// Refines the best-scoring guess of each distinct pose among `cands` (at
/// most `limit`; a guess a voxel from one already refined lands in the
/// same place) and keeps a refinement where it scores no worse. Every
/// guess is returned, best first; equal costs keep their order.
fn refine_distinct(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    cfg: &RegistrationConfig,
    mut cands: Vec<Candidate>,
    strategy: Strategy,
    limit: usize,
) -> (Vec<Candidate>, usize) {
    let (sj, tj) = (src.level(1), tgt.level(1));
    cands.sort_by(|a, b| a.cost.total_cmp(&b.cost));
    // Which guesses are refined depends on the guesses alone, so the
    // refinements run side by side (a small part's ICP is one chunk of
    // points, serial within itself; pairs-dev's median pair −7 %) and are
    // taken in order.
    let mut chosen: Vec<usize> = Vec::new();
    for (k, c0) in cands.iter().enumerate() {
        let close = chosen.iter().any(|&r| near(&cands[r].pose, &c0.pose, cfg.voxel));
        if cfg.refine && !close && chosen.len() < limit {
            chosen.push(k);
        }
    }
    let refined: Vec<(Pose, usize, f64)> = chosen
        .par_iter()
        .map(|&k| {
            let (p1, it) = refine(src, tgt, &cands[k].pose, cfg, false, None);
            (p1, it, shape_cost(sj, tj, &p1, cfg))
        })
        .collect();
    let mut iterations = 0;
    for (&k, &(p1, it, c1)) in chosen.iter().zip(&refined) {
        iterations += it;
        if c1 <= cands[k].cost {
            cands[k] = Candidate {
                pose: p1,
                cost: c1,
                strategy,
            };
        }
    }
    (cands, iterations)
}

/// What the feature path found: RANSAC's guesses over the seeds, refined.
struct Global {
    found: Found,
    ransac_iterations: usize,
    /// The two best guesses put the source in the same place (see `agree`).
    seeds_agree: bool,
    timings: Vec<(&'static str, f64)>,
}

/// Features → correspondences → RANSAC per seed → ICP of the distinct
/// guesses. `small`: either cloud has fewer base points than
/// `fine_features_below`.
fn global_search(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    cfg: &RegistrationConfig,
    seeds: &[u64],
    small: bool,
) -> Global {
    let mut timings = Vec::new();
    let t = Instant::now();
    let (sb, tb) = (src.level(1), tgt.level(1));
    if small {
        // Both voxel/2 levels are needed (to tell density, then for the
        // features or the last refinement): build them side by side.
        rayon::join(|| src.level(2), || tgt.level(2));
    }
    let fine = small && dense(src) && dense(tgt);
    let k = if fine { 2 } else { 1 };
    let (sf, tf) = (src.level(k), tgt.level(k));
    timings.push(("downsample_normals", ms(t)));

    let t = Instant::now();
    let (fs, ft) = rayon::join(
        || sf.features(&cfg.fpfh, cfg.voxel),
        || tf.features(&cfg.fpfh, cfg.voxel),
    );
    timings.push(("fpfh", ms(t)));

    let t = Instant::now();
    let corres = match_features(fs, ft, &cfg.correspondence);
    timings.push(("correspondences", ms(t)));

    let max_d = cfg.ransac.max_correspondence_distance;
    let scale = sf.voxel / cfg.voxel;
    let rcfg = RansacConfig {
        max_correspondence_distance: max_d * scale,
        ..cfg.ransac.clone()
    };
    let t = Instant::now();
    let mut ransac_iterations = 0;
    let mut globals: Vec<Candidate> = Vec::new();
    let large = sb.points().len() >= cfg.multistart.trust_agreeing_seeds_above;
    // The two best guesses so far (earlier seeds first among equals) put
    // the source in the same place: the same pose, or, for a large source,
    // poses that differ by a turn under which the source covers itself
    // (see `SELF_COVER`).
    let agree = |globals: &[Candidate]| {
        let mut order: Vec<&Candidate> = globals.iter().collect();
        order.sort_by(|a, b| a.cost.total_cmp(&b.cost));
        let [a, b, ..] = order[..] else {
            return false;
        };
        near(&a.pose, &b.pose, cfg.voxel) || (large && covers_itself(sb, &(a.pose.inverse() * b.pose), max_d))
    };
    for &seed in seeds {
        if let Some(g) = ransac(sf.points(), tf.points(), &tf.tree, &corres, &rcfg, seed) {
            ransac_iterations += g.iterations;
            globals.push(Candidate {
                pose: g.pose,
                cost: shape_cost(sb, tb, &g.pose, cfg),
                strategy: Strategy::Ransac,
            });
        }
        if cfg.stop_when_seeds_agree && agree(&globals) {
            break;
        }
    }
    let seeds_agree = agree(&globals);
    timings.push(("ransac", ms(t)));
    // Seeds mostly agree: refine the best-scoring guess of each distinct
    // pose only (at most `REFINED_PER_PAIR`).
    let t = Instant::now();
    let (candidates, icp_iterations) =
        refine_distinct(src, tgt, cfg, globals, Strategy::RansacIcp, REFINED_PER_PAIR);
    timings.push(("icp", ms(t)));
    Global {
        found: Found {
            candidates,
            icp_iterations,
        },
        ransac_iterations,
        seeds_agree,
        timings,
    }
}

/// The multi-start's poses, scored and the best refined.
fn multistart_search(src: &PreparedCloud, tgt: &PreparedCloud, cfg: &RegistrationConfig) -> Found {
    let max_d = cfg.ransac.max_correspondence_distance;
    let poses = multistart(src, tgt, &cfg.icp, &cfg.multistart, max_d);
    scored_starts(src, tgt, cfg, poses, Strategy::MultistartIcp)
}

/// Starts of the ring about the vertical (see `RegistrationConfig::up`;
/// `up` in both stored frames), scored and the best refined.
fn upright_search(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    cfg: &RegistrationConfig,
    up: &(Vector3<f64>, Vector3<f64>),
) -> Found {
    let max_d = cfg.ransac.max_correspondence_distance;
    let grid = upright_grid(&up.0, &up.1, UPRIGHT_STARTS);
    let poses = multistart_from(src, tgt, &cfg.icp, &cfg.multistart, max_d, &grid);
    scored_starts(src, tgt, cfg, poses, Strategy::UprightIcp)
}

/// Turns about the vertical that the upright search starts from (15°
/// apart: well inside ICP's basin of some 30°).
const UPRIGHT_STARTS: usize = 24;

/// A multi-start's poses scored on shape, the best refined.
fn scored_starts(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    cfg: &RegistrationConfig,
    poses: Vec<(Pose, crate::registration::Fit)>,
    refined: Strategy,
) -> Found {
    let (sj, tj) = (src.level(1), tgt.level(1));
    let starts: Vec<Candidate> = poses
        .into_iter()
        .map(|(p, _)| Candidate {
            pose: p,
            cost: shape_cost(sj, tj, &p, cfg),
            strategy: Strategy::Multistart,
        })
        .collect();
    let (candidates, icp_iterations) = refine_distinct(src, tgt, cfg, starts, refined, MULTISTART_REFINED);
    Found {
        candidates,
        icp_iterations,
    }
}

/// The best of several RANSAC seeds on one pair, as Match Policy runs
/// "several seeds per demo". What does not depend on the seed (features,
/// correspondences, the multi-start grid) is computed once, so `S` seeds
/// cost far less than `S` calls of [`register_prepared`]; with one seed
/// the two are the same. Seeds are tried in order and ties keep the
/// earlier one, so the result does not depend on the thread count.
///
/// Stage timings are each stage's own wall time; for a small source the
/// feature path and the multi-start run side by side, so they overlap.
pub fn register_seeds(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    cfg: &RegistrationConfig,
    seeds: &[u64],
) -> Registration {
    let total = Instant::now();
    let t = Instant::now();
    // The two clouds are independent until matching: prepare them side by
    // side (each preparation is itself parallel, but not wide enough to
    // fill the cores on small clouds).
    let (sj, tj) = rayon::join(|| src.level(1), || tgt.level(1));
    let small = sj.points().len().min(tj.points().len()) < cfg.fine_features_below;
    let level_ms = ms(t);

    // Candidates are judged on the two-way truncated Chamfer distance
    // between the base levels (see `truncated_chamfer`), plus their print's
    // disagreement where both clouds carry one (see `choose`).
    let max_d = cfg.ransac.max_correspondence_distance;
    let color_off = |p: &Pose| print_off(sj, tj, p, cfg);
    // The vertical in both stored frames, and how far a pose tips it.
    let up = cfg.up.map(|u| {
        let u = Vector3::new(u[0], u[1], u[2]).normalize();
        (
            src.frame().rotation.inverse() * u,
            tgt.frame().rotation.inverse() * u,
        )
    });
    let tilt = |p: &Pose| up.as_ref().map_or(0.0, |(us, ut)| (p.rotation * us).angle(ut));
    let judge = |p: &Pose| shape_cost(sj, tj, p, cfg);

    // A small source always gets the multi-start, which needs no features:
    // it runs beside the feature path. Each path's tail (one refinement of
    // a few hundred points, serial within itself) then overlaps the other's
    // parallel work instead of leaving a core idle. The candidates are
    // listed in the same order either way, so the choice is the same.
    let always = sj.points().len() < cfg.multistart.small_points;
    let timed_multistart = || {
        let t = Instant::now();
        let m = multistart_search(src, tgt, cfg);
        (m, ms(t))
    };
    let (global, early) = if always {
        let (g, m) = rayon::join(|| global_search(src, tgt, cfg, seeds, small), timed_multistart);
        (g, Some(m))
    } else {
        (global_search(src, tgt, cfg, seeds, small), None)
    };
    let seeds_agree = global.seeds_agree;
    let large = sj.points().len() >= cfg.multistart.trust_agreeing_seeds_above;
    // Weak: the shape does not fit well enough to trust features alone,
    // or it fits and the print does not (a printed, near-symmetric part on
    // its other turn, which RANSAC's seeds may all agree on).
    // A large source whose seeds agree is trusted on fitness (see
    // `trust_agreeing_seeds_above`).
    let trusted = seeds_agree && large;
    let (starts, multistart_ms) = match early {
        Some((found, t)) => (Some(found), t),
        None => {
            // The stage's time includes deciding whether to run it.
            let t = Instant::now();
            let weak = choose(&global.found.candidates, cfg, &color_off, &tilt).is_none_or(|b| {
                (!trusted
                    && evaluate(sj.points(), &tgt.level(2).tree, &b.pose, max_d).fitness
                        < cfg.multistart.below_fitness)
                    || color_off(&b.pose).is_some_and(|off| off > cfg.multistart.above_color_disagreement)
            });
            (weak.then(|| multistart_search(src, tgt, cfg)), ms(t))
        }
    };
    let ran_multistart = starts.is_some();
    let t = Instant::now();
    let ring = up.as_ref().map(|up| upright_search(src, tgt, cfg, up));
    let upright_ms = ms(t);

    let mut timings: BTreeMap<&'static str, f64> = global.timings.into_iter().collect();
    timings.insert(
        "downsample_normals",
        level_ms + timings.get("downsample_normals").unwrap_or(&0.0),
    );
    timings.insert("multistart", multistart_ms);
    timings.insert("upright", upright_ms);
    // Every candidate is kept; `choose` takes the best of them.
    let mut candidates: Vec<Candidate> = Vec::new();
    let mut icp_iterations = 0;
    for found in std::iter::once(global.found).chain(starts).chain(ring) {
        candidates.extend(found.candidates);
        icp_iterations += found.icp_iterations;
    }
    let ransac_iterations = global.ransac_iterations;
    // Where the best fit tips the part over and no upright pose comes near
    // it, the same fit stood upright about the part's centre, refined,
    // competes too: a partial view of a cube (one camera, a face hidden
    // under the hand) may fit its demo best with one face swapped for
    // another, and a part at rest is seldom tipped against its demo.
    if let Some(up) = up.as_ref()
        && let Some(best) = choose(&candidates, cfg, &color_off, &tilt)
        && tilt(&best.pose) > UPRIGHT_TILT.to_radians()
    {
        let stood = stood_upright(&best.pose, up, sj.points());
        let start = Candidate {
            pose: stood,
            cost: judge(&stood),
            strategy: Strategy::Multistart,
        };
        let (found, it) = refine_distinct(src, tgt, cfg, vec![start], Strategy::UprightIcp, 1);
        candidates.extend(found);
        icp_iterations += it;
    }

    let chosen = choose(&candidates, cfg, &color_off, &tilt).unwrap_or(Candidate {
        pose: Pose::identity(),
        cost: judge(&Pose::identity()),
        strategy: Strategy::None,
    });
    let t = Instant::now();
    let ranked = |cost: f64, pose: &Pose| cost + cfg.color_weight * color_off(pose).unwrap_or(0.0);
    let refined = |c: &Candidate| finish(src, tgt, cfg, c, up.as_ref(), small, &judge, &color_off, &tilt);
    let mut best = refined(&chosen);
    icp_iterations += best.iterations;
    // A rival refined as the choice was must come within the slack of it
    // overall and win on the points the two disagree on (see `TurnTest`):
    // overall, the body's noise decides, and either may come out ahead.
    if let Some(turns) = cfg.turns.as_ref().filter(|_| chosen.strategy != Strategy::None) {
        let chosen_total = ranked(best.cost, &best.pose);
        for rival in rivals(
            &candidates,
            &chosen,
            turns,
            cfg,
            &|c| ranked(c.cost, &c.pose),
            &tilt,
        ) {
            let f = refined(&rival);
            icp_iterations += f.iterations;
            if ranked(f.cost, &f.pose) <= chosen_total + turns.slack * cfg.voxel
                && let Some((mine, theirs)) = decisive(sj, tj, &best.pose, &f.pose, cfg)
                && theirs < mine - turns.gain * cfg.voxel
            {
                best = f;
            }
        }
    }
    if let Some((us, _)) = up.as_ref()
        && chosen.strategy != Strategy::None
    {
        let (turned, iterations) = print_turn(sj, tj, cfg, us, &best, &judge, &color_off, &refined);
        icp_iterations += iterations;
        best = turned.unwrap_or(best);
    }
    let Finished {
        pose: transform,
        cost,
        scale,
        strategy,
        ..
    } = best;
    timings.insert("symmetric", ms(t));
    // The reported fitness is Open3D's (geometric, at the RANSAC distance),
    // against the finest target level, where RMSE sees sub-voxel gains.
    let fit = evaluate(sj.points(), &tgt.level(2).tree, &transform, max_d);
    timings.insert("total", ms(total));
    Registration {
        // Back from the clouds' stored frames to the caller's.
        transform: tgt.frame() * transform * src.frame().inverse(),
        fitness: fit.fitness,
        inlier_rmse: fit.inlier_rmse,
        score: cost,
        color_disagreement: color_off(&transform),
        scale,
        ransac_iterations,
        icp_iterations,
        multistart: ran_multistart,
        seeds_agree_on_large: trusted,
        strategy,
        timings_ms: timings,
    }
}

/// Candidates turned from the chosen one by `min_turn_deg` or more (and
/// not near each other) whose total is within `rival_slack` voxels of the
/// chosen one's and that are as upright as it is: the other turns of a
/// part whose bulk fits alike under them (see `TurnTest`).
fn rivals(
    all: &[Candidate],
    chosen: &Candidate,
    turns: &TurnTest,
    cfg: &RegistrationConfig,
    total: &dyn Fn(&Candidate) -> f64,
    tilt: &dyn Fn(&Pose) -> f64,
) -> Vec<Candidate> {
    let limit = total(chosen) + turns.rival_slack * cfg.voxel;
    let upright = |p: &Pose| tilt(p) <= UPRIGHT_TILT.to_radians();
    let mut sorted: Vec<(f64, &Candidate)> = all.iter().map(|c| (total(c), c)).collect();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out: Vec<Candidate> = Vec::new();
    for (t, c) in sorted {
        if t > limit || out.len() >= turns.rivals {
            break;
        }
        if upright(&c.pose) != upright(&chosen.pose)
            || (chosen.pose.inverse() * c.pose).rotation.angle() < turns.min_turn_deg.to_radians()
            || out.iter().any(|o| near(&o.pose, &c.pose, cfg.voxel))
        {
            continue;
        }
        out.push(*c);
    }
    out
}

/// Distance (voxels) past which a point moved by the turn between two
/// poses counts as off the part: what the two poses disagree on.
const DECISIVE_OFF: f64 = 2.0;
/// Least share of each cloud's points that two poses must disagree on for
/// `decisive` to judge: a part's feature, not its edges' noise. Between a
/// mug's yaws 18-35 % of either cloud; between a square peg's turns on
/// the stereo rig 2-7 %, and there the few points of its smoothed corners
/// favoured either turn by 1.5-3 mm.
const DECISIVE_MIN_SHARE: f64 = 0.1;

/// Two poses' shape costs on the points they disagree on, `(a's, b's)`:
/// the source points that the turn from `a` to `b` moves off the source,
/// and the target points that it moves off the target. Where two poses
/// differ by a turn under which the part's bulk is symmetric (a mug's
/// body about its axis), the mean over every point is the body's noise,
/// the same under both; the few points the turn moves off the part (the
/// handle) are what tells them apart. `None` where too few points differ
/// (a cube's or a peg's turns, see `DECISIVE_MIN_SHARE`).
fn decisive(sj: &Level, tj: &Level, a: &Pose, b: &Pose, cfg: &RegistrationConfig) -> Option<(f64, f64)> {
    let off = DECISIVE_OFF * cfg.voxel;
    let moved_off = |points: &[[f32; 3]], tree: &super::neighbors::KdTree, turn: &Pose| -> Vec<[f32; 3]> {
        let within = tree.within(off as f32);
        points
            .iter()
            .filter(|p| {
                let q = turn * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                // Without a grid `nearest` answers beyond the radius too.
                within
                    .nearest(&[q.x as f32, q.y as f32, q.z as f32])
                    .is_none_or(|(_, d2)| d2 as f64 > off * off)
            })
            .copied()
            .collect()
    };
    let src = moved_off(sj.points(), &sj.tree, &(a.inverse() * b));
    let tgt = moved_off(tj.points(), &tj.tree, &(b * a.inverse()));
    let share =
        |part: &[[f32; 3]], of: &[[f32; 3]]| part.len() as f64 >= DECISIVE_MIN_SHARE * of.len() as f64;
    if !share(&src, sj.points()) || !share(&tgt, tj.points()) {
        return None;
    }
    let cost = |pose: &Pose| shape_cost_of(&src, sj, &tgt, tj, pose, cfg);
    Some((cost(a), cost(b)))
}

/// A candidate after the refinements that follow the choice.
#[derive(Clone, Copy)]
struct Finished {
    pose: Pose,
    cost: f64,
    scale: f64,
    strategy: Strategy,
    iterations: usize,
}

/// The refinements of a chosen candidate: levelled where it is near level,
/// then symmetric (geometry both ways), then colored where a print helps.
#[allow(clippy::too_many_arguments)]
fn finish(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    cfg: &RegistrationConfig,
    chosen: &Candidate,
    up: Option<&(Vector3<f64>, Vector3<f64>)>,
    small: bool,
    judge: &dyn Fn(&Pose) -> f64,
    color_off: &dyn Fn(&Pose) -> Option<f64>,
    tilt: &dyn Fn(&Pose) -> f64,
) -> Finished {
    let sj = src.level(1);
    let strategy = chosen.strategy;
    let (mut transform, mut cost) = (chosen.pose, chosen.cost);
    let mut icp_iterations = 0;
    // A near-level pose of a resting part is levelled, and stays level
    // through the refinements (see `level`).
    let levelled = up.filter(|_| {
        cfg.level_below > 0.0
            && strategy != Strategy::None
            && tilt(&transform) <= cfg.level_below.to_radians()
    });
    if let Some((us, ut)) = levelled {
        let centre = centre(sj.points());
        transform = super::level::level(&transform, us, ut, &centre);
        cost = judge(&transform);
    }
    let axis = levelled.map(|(_, ut)| [ut.x, ut.y, ut.z]);
    let mut scale = 1.0;
    // Geometry refines both ways (see `symmetric`).
    if cfg.refine && strategy != Strategy::None {
        // A scale is observable only where the source surrounds its centre
        // (views from several sides); a one-sided view trades it against
        // the shift along the line of sight.
        let surrounded = super::multistart::mean_normal(src.level(1).normals()).is_none();
        let sym = SymmetricConfig {
            max_scale_change: if surrounded {
                cfg.symmetric.max_scale_change_surrounded
            } else {
                cfg.symmetric.max_scale_change
            },
            axis,
            ..cfg.symmetric.clone()
        };
        // A small part (see `fine_features_below`) is refined on both
        // sides' voxel/2 levels: a cloud that arrives voxelised at the base
        // voxel keeps its own points there, where the base level would
        // grid it again and merge neighbours into centroids that leave the
        // surface at its edges, a large share of a small part's points
        // (from the truth, the 2.4 cm cubes of `../shared/pairs-dev` settle
        // 1.6° off on average at the base level, 1.4° at voxel/2). A
        // larger part keeps the base level's merging, which also smooths
        // the doubled surface of slightly miscalibrated cameras (on the
        // real-rig benchmark, voxel/2 everywhere lost 3 of 270 keyframes).
        //
        // The robust weights (`kernel`, `min_normal_cos`) are for small
        // parts too, where a few pairs across an edge turn the part by
        // degrees (pairs-dev at 2°/2 mm: 77.5 → 82.5 %). A large part has
        // pairs enough, and on a miscalibrated rig its doubled surfaces
        // are a millimetre or two apart, a spread the kernel would cut in
        // half (open-door lost 3 of 30 keyframes with it).
        let r = if small {
            let back = tgt.level(if dense(tgt) { 1 } else { 2 });
            refine_symmetric(src.level(2), tgt.level(2), back, &transform, &sym)
        } else {
            let plain = SymmetricConfig {
                kernel: f64::INFINITY,
                min_normal_cos: std::f64::consts::FRAC_1_SQRT_2,
                ..sym
            };
            refine_symmetric(finest(src), finest(tgt), tgt.level(1), &transform, &plain)
        };
        icp_iterations += r.iterations;
        let c1 = judge(&r.pose);
        if c1 <= cost + SYMMETRIC_SLACK * cfg.voxel {
            (transform, cost, scale) = (r.pose, c1, r.scale);
        }
    }
    // Then color, only where it measurably helps: where both clouds carry
    // a print (see `Level::albedo`), a colored ICP from there is kept if
    // the print now agrees better and the shape fits as well; a print pins
    // what geometry leaves loose (a slide along a symmetric surface), and
    // it sees finer than the voxel.
    if cfg.refine
        && cfg.icp.use_color
        && strategy != Strategy::None
        && let Some(before) = color_off(&transform)
    {
        let (p1, it) = refine(src, tgt, &transform, cfg, true, axis);
        icp_iterations += it;
        let c1 = judge(&p1);
        if c1 <= cost + COLOR_SLACK * cfg.voxel && color_off(&p1).is_some_and(|after| after < before) {
            (transform, cost) = (p1, c1);
        }
    }
    Finished {
        pose: transform,
        cost,
        scale,
        strategy,
        iterations: icp_iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::NormalConfig;
    use nalgebra::{UnitQuaternion, Vector3};

    /// A pose that tips the part over, stood upright: it keeps the
    /// vertical, puts the part's centre where the tipped pose did, and
    /// keeps the turn about the vertical.
    #[test]
    fn a_tipped_pose_stood_upright_keeps_the_parts_centre_and_heading() {
        let z = Vector3::z();
        let tip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 80f64.to_radians());
        let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians());
        let pose = Pose::from_parts(nalgebra::Translation3::new(0.1, -0.2, 0.05), tip * yaw);
        let src = [[0.01f32, 0.0, 0.0], [0.03, 0.02, 0.0], [0.02, 0.01, 0.03]];
        let stood = stood_upright(&pose, &(z, z), &src);
        assert!((stood.rotation * z).angle(&z) < 1e-9);
        let c = nalgebra::Point3::new(0.02, 0.01, 0.01);
        assert!(((stood * c) - (pose * c)).norm() < 1e-9);
        assert!(stood.rotation.angle_to(&yaw) < 1e-9, "{:?}", stood.rotation);
    }

    /// `ranking_cost` gives, for a registration's answer in the caller's
    /// frames, what the engine ranked that answer by (its shape cost plus
    /// the weighted print term), and a pose a centimetre off costs more.
    #[test]
    fn ranking_cost_is_what_the_engine_ranks_its_answer_by() {
        // Three printed faces of a 10 cm corner, seen from inside.
        let (mut points, mut colors) = (Vec::new(), Vec::new());
        for i in 0..50 {
            for j in 0..50 {
                let (u, v) = (i as f32 * 0.002, j as f32 * 0.002);
                for p in [[u, v, 0.0], [u, 0.0, v], [0.0, u, v]] {
                    let g = (128.0 + 100.0 * ((p[0] + 2.0 * p[1] + 3.0 * p[2]) * 60.0).sin()) as u8;
                    points.push(p);
                    colors.push([g, g, g]);
                }
            }
        }
        let source = PointCloud {
            points,
            colors: Some(colors),
            ..PointCloud::default()
        };
        let truth = Pose::from_parts(
            nalgebra::Translation3::new(0.05, -0.02, 0.01),
            UnitQuaternion::from_euler_angles(0.2, -0.1, 0.4),
        );
        let target = source.transformed(&truth);
        let cfg = RegistrationConfig::default();
        // The target in its canonical frame, the source in the caller's:
        // the cost must be the same pose's either way.
        let s = PreparedCloud::new(&source, cfg.voxel, &cfg.normals, None, "source").unwrap();
        let t = PreparedCloud::canonical(&target, cfg.voxel, &cfg.normals, "target").unwrap();
        assert!(
            t.frame().translation.vector.norm() > 0.01,
            "a frame other than the caller's"
        );
        let r = register_prepared(&s, &t, &cfg, 0);
        let print = r.color_disagreement.expect("both clouds are printed");
        let cost = ranking_cost(&s, &t, &r.transform, &cfg);
        let ranked = r.score + cfg.color_weight * print;
        assert!(
            (cost - ranked).abs() < 1e-6,
            "{cost} against the engine's {ranked}"
        );
        let (err, _) = mp_library::pose::pose_error(&r.transform, &truth);
        assert!(err < 1e-3, "the corner registers ({:.2} mm off)", err * 1e3);
        let shifted = Pose::from_parts(
            nalgebra::Translation3::new(0.01, 0.0, 0.0),
            UnitQuaternion::identity(),
        ) * r.transform;
        assert!(ranking_cost(&s, &t, &shifted, &cfg) > cost + 1e-3);
    }

    /// A mug (8 cm body, a 3 cm handle) as cameras at the given azimuths (degrees)
    /// see it: the points whose outward normal faces one of them, each
    /// with the direction toward that camera as its view hint.
    fn mug_seen_from(azimuths_deg: &[f64], handle: f64) -> PointCloud {
        let mut surface: Vec<([f64; 3], [f64; 3])> = Vec::new();
        for k in 0..34 {
            let z = 0.003 * k as f64;
            for i in 0..84 {
                let a = i as f64 * std::f64::consts::TAU / 84.0;
                surface.push(([0.04 * a.cos(), 0.04 * a.sin(), z], [a.cos(), a.sin(), 0.0]));
            }
        }
        // The handle: a 1.2 cm bar at azimuth `handle`, 3 cm out, 3-7 cm up.
        let (c, s) = (handle.to_radians().cos(), handle.to_radians().sin());
        for k in 0..14 {
            let z = 0.03 + 0.003 * k as f64;
            for j in 0..10 {
                let r = 0.04 + 0.003 * j as f64;
                for (w, n) in [(-0.006, [s, -c, 0.0]), (0.006, [-s, c, 0.0])] {
                    surface.push(([r * c - w * s, r * s + w * c, z], n));
                }
            }
        }
        let cams: Vec<[f64; 3]> = azimuths_deg
            .iter()
            .map(|a| [a.to_radians().cos(), a.to_radians().sin(), 0.5])
            .collect();
        let mut cloud = PointCloud {
            normals: Some(Vec::new()),
            ..PointCloud::default()
        };
        for (p, n) in surface {
            if let Some(v) = cams
                .iter()
                .find(|v| n[0] * v[0] + n[1] * v[1] + n[2] * v[2] > 0.1)
            {
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                cloud.points.push([p[0] as f32, p[1] as f32, p[2] as f32]);
                if let Some(ns) = cloud.normals.as_mut() {
                    ns.push([(v[0] / l) as f32, (v[1] / l) as f32, (v[2] / l) as f32]);
                }
            }
        }
        cloud
    }

    /// Two recordings of one mug rarely see the same sides. Where the
    /// observed cameras missed a side the demo's saw, a wrong yaw that
    /// turns the seen sides onto each other explains the demo's points
    /// better than the truth does, and the plain score prefers it (it
    /// gave policy-dev's mug a grasp 12 cm off). The demo's points behind
    /// the observed surface are no evidence against a pose; its handle in
    /// space the observed cameras saw empty is.
    #[test]
    fn a_side_the_cameras_did_not_see_does_not_outweigh_the_handle() {
        let demo = mug_seen_from(&[0.0, 60.0, 120.0], 225.0);
        let observed = mug_seen_from(&[120.0, 180.0, 240.0], 225.0);
        let no_hints = PointCloud {
            normals: None,
            ..demo
        };
        let tgt =
            PreparedCloud::canonical(&no_hints, 0.004, &NormalConfig::for_voxel(0.004), "demo").unwrap();
        let src = PreparedCloud::canonical(&observed, 0.004, &NormalConfig::for_voxel(0.004), "observed")
            .unwrap()
            .with_view_hints();
        // The policy's score, and the same without the test of sides.
        let seen = crate::policy::PolicyConfig::default().registration;
        let plain = RegistrationConfig {
            score_unseen: None,
            ..seen.clone()
        };
        // The best turn about the mug's axis under each score, by degrees.
        let best_yaw = |c: &RegistrationConfig| {
            (-180i32..180)
                .map(|deg| {
                    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), (deg as f64).to_radians());
                    let pose = Pose::from_parts(nalgebra::Translation3::identity(), turn);
                    (ranking_cost(&src, &tgt, &pose, c), deg)
                })
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(_, deg)| deg)
                .unwrap()
        };
        let (p, s) = (best_yaw(&plain), best_yaw(&seen));
        eprintln!("best yaw: plain {p}°, seen {s}°");
        assert!(p.abs() > 30, "the case needs the plain score fooled: {p}°");
        assert!(s.abs() <= 3, "{s}°");
    }

    /// Two yaws of a mug a third of a turn apart disagree on its handle
    /// and on the sides seen: those points favour the right yaw by far
    /// more than `TurnTest::gain`, whichever of the two is asked first. A
    /// cube seen all round is laid on itself by a quarter turn, which
    /// leaves too few points to judge on.
    #[test]
    fn the_points_two_turns_disagree_on_tell_a_mugs_yaw_and_not_a_cubes() {
        let cfg = crate::policy::PolicyConfig::default().registration;
        let prep = |c: &PointCloud| PreparedCloud::new(c, cfg.voxel, &cfg.normals, None, "part").unwrap();
        // The demo's mug seen by other cameras, and elsewhere on the table.
        let right = Pose::from_parts(
            nalgebra::Translation3::new(0.1, -0.05, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 40f64.to_radians()),
        );
        let demo = PointCloud {
            normals: None,
            ..mug_seen_from(&[30.0, 90.0, 150.0], 45.0)
        }
        .transformed(&right);
        let (src, tgt) = (
            prep(&mug_seen_from(&[0.0, 60.0, 120.0], 45.0)).with_view_hints(),
            prep(&demo),
        );
        let third = Pose::from_parts(
            nalgebra::Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 120f64.to_radians()),
        );
        let wrong = right * third;
        let gain = TurnTest::default().gain * cfg.voxel;
        let (sj, tj) = (src.level(1), tgt.level(1));
        // Either order, the right yaw wins on the points of disagreement.
        for (first, right_first) in [(&right, true), (&wrong, false)] {
            let second = if right_first { &wrong } else { &right };
            let (c1, c2) = decisive(sj, tj, first, second, &cfg).expect("the handle disagrees");
            let (r, w) = if right_first { (c1, c2) } else { (c2, c1) };
            assert!(
                w - r > 2.0 * gain,
                "right first: {right_first}; right {:.2} mm, a third of a turn off {:.2} mm",
                r * 1e3,
                w * 1e3
            );
        }

        let mut points = Vec::new();
        for i in 0..=12 {
            for j in 0..=12 {
                let (u, v) = (i as f32 * 0.002 - 0.012, j as f32 * 0.002 - 0.012);
                points.extend([
                    [u, v, 0.012],
                    [u, -0.012, v],
                    [u, 0.012, v],
                    [-0.012, u, v],
                    [0.012, u, v],
                ]);
            }
        }
        let cube = prep(&PointCloud {
            points,
            ..PointCloud::default()
        });
        let quarter = Pose::from_parts(
            nalgebra::Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        let still = Pose::identity();
        assert_eq!(
            decisive(cube.level(1), cube.level(1), &still, &quarter, &cfg),
            None
        );
        // Not the cube's symmetry: a quarter turn about another axis.
        let elsewhere = Pose::translation(0.01, 0.0, 0.0) * quarter;
        assert!(decisive(cube.level(1), cube.level(1), &still, &elsewhere, &cfg).is_some());
    }

    /// A 20 cm disc seen face on covers itself under any turn about its
    /// axis, and under no tilt; a shift by half the disc is no symmetry
    /// either.
    #[test]
    fn a_disc_covers_itself_under_turns_about_its_axis_only() {
        let mut points = Vec::new();
        for i in -60..=60 {
            for j in -60..=60 {
                let (x, y) = (i as f32 * 0.0017, j as f32 * 0.0017);
                if x * x + y * y <= 0.1 * 0.1 {
                    points.push([x, y, 0.0]);
                }
            }
        }
        let cloud = PointCloud {
            points,
            ..PointCloud::default()
        };
        let cfg = RegistrationConfig::default();
        let disc = PreparedCloud::new(&cloud, cfg.voxel, &cfg.normals, None, "disc").unwrap();
        let level = disc.level(1);
        assert!(level.points().len() >= cfg.multistart.trust_agreeing_seeds_above);
        let d = cfg.ransac.max_correspondence_distance;
        let about = |axis: Vector3<f64>, deg: f64| {
            Pose::from_parts(
                Default::default(),
                UnitQuaternion::from_scaled_axis(axis * deg.to_radians()),
            )
        };
        // The stored cloud is in its canonical frame: the axis is the
        // direction of least spread.
        let frame = disc.frame();
        let axis = frame.rotation.inverse() * Vector3::z();
        for deg in [30.0, 90.0, 137.0, 180.0] {
            assert!(
                covers_itself(level, &about(axis, deg), d),
                "{deg}° about the axis"
            );
        }
        let across = axis
            .cross(&Vector3::x())
            .try_normalize(1e-6)
            .unwrap_or(axis.cross(&Vector3::y()).normalize());
        for deg in [30.0, 90.0] {
            assert!(!covers_itself(level, &about(across, deg), d), "{deg}° tilt");
        }
        let shifted = Pose::from_parts(
            nalgebra::Translation3::from(across * 0.1),
            UnitQuaternion::identity(),
        );
        assert!(!covers_itself(level, &shifted, d), "shifted by half the disc");
    }

    /// A square socket (9 cm, 2 cm tall) with a dark face plate along one
    /// axis (6 x 2.4 cm) fits its shape alike under every quarter turn,
    /// and only the plate tells the half turns that are right from the
    /// quarter turns that are not. Given the wrong quarter turn as the
    /// answer, `print_turn` finds a right one; given a right one, it keeps
    /// it.
    #[test]
    fn a_square_parts_print_tells_its_quarter_turns_apart() {
        let (mut points, mut colors) = (Vec::new(), Vec::new());
        let mut put = |p: [f32; 3], dark: bool| {
            points.push(p);
            colors.push(if dark { [40, 40, 40] } else { [235, 235, 225] });
        };
        for i in 0..=45 {
            for j in 0..=45 {
                let (u, v) = (i as f32 * 0.002 - 0.045, j as f32 * 0.002 - 0.045);
                put([u, v, 0.02], u.abs() <= 0.03 && v.abs() <= 0.012);
                if j <= 10 {
                    let z = j as f32 * 0.002;
                    for p in [[u, -0.045, z], [u, 0.045, z], [-0.045, u, z], [0.045, u, z]] {
                        put(p, false);
                    }
                }
            }
        }
        let socket = PointCloud {
            points,
            colors: Some(colors),
            ..PointCloud::default()
        };
        let cfg = crate::policy::PolicyConfig::default().registration;
        let placed = Pose::from_parts(
            nalgebra::Translation3::new(0.1, -0.2, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7),
        );
        let tgt = PreparedCloud::canonical(&socket, cfg.voxel, &cfg.normals, "demo").unwrap();
        let src = PreparedCloud::new(
            &socket.transformed(&placed),
            cfg.voxel,
            &cfg.normals,
            None,
            "observed",
        )
        .unwrap();
        let (sj, tj) = (src.level(1), tgt.level(1));
        // The vertical and the right answer in the clouds' stored frames.
        let up = (
            src.frame().rotation.inverse() * Vector3::z(),
            tgt.frame().rotation.inverse() * Vector3::z(),
        );
        let right = tgt.frame().inverse() * placed.inverse() * src.frame();
        let judge = |p: &Pose| shape_cost(sj, tj, p, &cfg);
        let color_off = |p: &Pose| print_off(sj, tj, p, &cfg);
        let tilt = |p: &Pose| (p.rotation * up.0).angle(&up.1);
        let refined =
            |c: &Candidate| finish(&src, &tgt, &cfg, c, Some(&up), false, &judge, &color_off, &tilt);
        let answer = |pose: Pose| Finished {
            pose,
            cost: judge(&pose),
            scale: 1.0,
            strategy: Strategy::RansacIcp,
            iterations: 0,
        };
        // Off a right answer by degrees, up to the plate's half turn.
        let off = |p: &Pose| {
            let deg = (right.inverse() * p).rotation.angle().to_degrees();
            deg.min((180.0 - deg).abs())
        };
        let wrong = right * quarter_turns(sj.points(), &up.0)[0];
        assert!(off(&wrong) > 89.0);
        let (found, _) = print_turn(sj, tj, &cfg, &up.0, &answer(wrong), &judge, &color_off, &refined);
        let found = found.expect("the print prefers a right turn");
        assert!(off(&found.pose) < 1.0, "{:.1}° off", off(&found.pose));
        // And in the right place: the socket's centre where the truth puts it.
        let c = nalgebra::Point3::from(centre(sj.points()));
        let shift = (found.pose * c - right * c).norm();
        assert!(shift < 1e-3, "{:.2} mm off", shift * 1e3);
        let (kept, _) = print_turn(sj, tj, &cfg, &up.0, &answer(right), &judge, &color_off, &refined);
        assert!(kept.is_none(), "a right answer is kept");
    }
}
