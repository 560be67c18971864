//! Multi-start ICP over a grid of rotations: the fallback for clouds too
//! small or too featureless for FPFH.
//!
//! A 2-3 cm part gives a few hundred points, and an FPFH radius of five
//! voxels then covers the whole part, so every feature looks alike and
//! RANSAC's guess is a coin toss. Small clouds are exactly where ICP from
//! many starting rotations is cheap, and its basin (some 30°) is wide
//! enough that a grid of ~100 rotations always has one start inside it.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::evaluate::{Fit, evaluate_serial};
use super::icp::{IcpConfig, icp_level};
use super::prepared::PreparedCloud;
use super::v3;

#[derive(Clone, Debug, PartialEq)]
pub struct MultistartConfig {
    /// Run when the best fitness after RANSAC and ICP is below this.
    /// Default 0.97: on one-sided views against a model, a right answer
    /// scores 0.99-1.0 and RANSAC's wrong ones 0.35-0.97 (measured on
    /// `mp-datasets registration-pairs`).
    pub below_fitness: f64,
    /// Also run when both clouds carry a print and the best candidate's
    /// albedo disagreement is above this (normalised gray level). Default
    /// 0.08: right poses measure 0.03-0.06.
    pub above_color_disagreement: f64,
    /// Always run when the source has fewer points than this at the base
    /// voxel. Default 400.
    pub small_points: usize,
    /// Skip the run that a low fitness alone would call for when the
    /// source has at least this many points at the base voxel and two
    /// RANSAC seeds agree on the best pose. Default 1600: a large part has
    /// features enough for RANSAC, and its one-sided view overlaps a demo's
    /// by 0.78-0.95 (below `below_fitness`) whatever the pose, so the
    /// low fitness says nothing there. A print's disagreement still runs it.
    pub trust_agreeing_seeds_above: usize,
    /// Starting rotations. Default 96.
    pub rotations: usize,
    /// Coarse ICP iterations for a start that survives every round of
    /// successive halving. Default 15.
    pub iterations: usize,
    /// Starts refined further at the base level. Default 6.
    pub keep: usize,
    /// ICP iterations of each kept start at the base level: enough to rank
    /// them; the winner is refined fully afterwards. Default 10.
    pub base_iterations: usize,
    /// Correspondence distance of the coarse ICP from each start, metres.
    /// Default 6·voxel: a one-sided view's centroid sits several
    /// centimetres from the whole object's, and the first iterations must
    /// reach across that gap.
    pub coarse_distance: f64,
}

impl MultistartConfig {
    pub fn for_voxel(voxel: f64) -> Self {
        Self {
            below_fitness: 0.97,
            above_color_disagreement: 0.08,
            small_points: 400,
            trust_agreeing_seeds_above: 1600,
            rotations: 96,
            iterations: 15,
            keep: 6,
            base_iterations: 10,
            coarse_distance: 6.0 * voxel,
        }
    }
}

/// The direction a one-sided view was seen from: the mean of its outward
/// normals, if they agree enough (length of the mean ≥ 0.3) to mean one.
pub(crate) fn mean_normal(normals: &[[f32; 3]]) -> Option<Vector3<f64>> {
    if normals.is_empty() {
        return None;
    }
    let m = normals.iter().map(|n| v3(*n)).sum::<Vector3<f64>>() / normals.len() as f64;
    (m.norm() >= 0.3).then(|| m.normalize())
}

/// `n` rotations spread evenly over SO(3) (Alexa's super-Fibonacci
/// spirals, 2022): deterministic, no clustering at the poles.
pub fn rotation_grid(n: usize) -> Vec<UnitQuaternion<f64>> {
    const PHI: f64 = std::f64::consts::SQRT_2;
    const PSI: f64 = 1.533_751_168_755_204_3;
    (0..n)
        .map(|i| {
            let s = i as f64 + 0.5;
            let r = (s / n as f64).sqrt();
            let rr = (1.0 - s / n as f64).sqrt();
            let a = 2.0 * std::f64::consts::PI * s / PHI;
            let b = 2.0 * std::f64::consts::PI * s / PSI;
            UnitQuaternion::from_quaternion(Quaternion::new(
                rr * b.cos(),
                r * a.sin(),
                r * a.cos(),
                rr * b.sin(),
            ))
        })
        .collect()
}

/// The `keep` best poses from the rotation grid (centroids aligned first),
/// ranked by geometric fitness at the base level with `max_distance`, best
/// first. The caller makes the final choice, since near-symmetric shapes
/// leave several candidates with equal geometric fitness.
pub fn multistart(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    icp: &IcpConfig,
    cfg: &MultistartConfig,
    max_distance: f64,
) -> Vec<(Isometry3<f64>, Fit)> {
    multistart_from(src, tgt, icp, cfg, max_distance, &rotation_grid(cfg.rotations))
}

/// `n` rotations that take `up_s` onto `up_t` (unit vectors, the
/// vertical in the source's and the target's stored frames), evenly
/// spaced about `up_t`: the starts for parts that rest on the same
/// surface, which differ by a turn about the vertical.
pub fn upright_grid(up_s: &Vector3<f64>, up_t: &Vector3<f64>, n: usize) -> Vec<UnitQuaternion<f64>> {
    let level = UnitQuaternion::rotation_between(up_s, up_t)
        .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&orthogonal(up_s), std::f64::consts::PI));
    let axis = nalgebra::Unit::new_normalize(*up_t);
    (0..n)
        .map(|k| UnitQuaternion::from_axis_angle(&axis, std::f64::consts::TAU * k as f64 / n as f64) * level)
        .collect()
}

/// A unit vector orthogonal to `v` (the axis of a half turn that flips it).
fn orthogonal(v: &Vector3<f64>) -> nalgebra::Unit<Vector3<f64>> {
    let other = if v.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    nalgebra::Unit::new_normalize(v.cross(&other))
}

/// [`multistart`] from the given starting rotations.
pub fn multistart_from(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    icp: &IcpConfig,
    cfg: &MultistartConfig,
    max_distance: f64,
    grid: &[UnitQuaternion<f64>],
) -> Vec<(Isometry3<f64>, Fit)> {
    let (sc, tc) = (src.level(1), tgt.level(1));
    let cs = src.raw().centroid();
    let ct = tgt.raw().centroid();
    let coarse_s = src.level(0);
    let coarse_t = tgt.level(0);
    let coarse_target = coarse_t.as_target(icp.max_correspondence_distance[0]);
    let coarse_distance = cfg.coarse_distance.max(icp.max_correspondence_distance[0]);
    let coarse_source = coarse_s.as_source();
    let point_to_plane = IcpConfig {
        use_color: false,
        ..icp.clone()
    };
    let view = mean_normal(sc.normals());
    let target_points = tc.points();
    // Each rotation starts from two translations: centroids aligned (right
    // when both clouds see the whole object), and, when the source is a
    // one-sided view (its normals agree on a direction, the camera's), its
    // front surface aligned with the target's front in that direction,
    // since a view's centroid sits well in front of the object's.
    let inits: Vec<Isometry3<f64>> = grid
        .iter()
        .flat_map(|q| {
            let centred = Isometry3::from_parts(Translation3::from(ct - q * cs), *q);
            let front = view.map(|n| {
                let u = q * n;
                let h_t = target_points
                    .iter()
                    .map(|p| v3(*p).dot(&u))
                    .fold(f64::MIN, f64::max);
                let h_s = sc
                    .points()
                    .iter()
                    .map(|p| (q * v3(*p)).dot(&u))
                    .fold(f64::MIN, f64::max);
                let t = ct - q * cs;
                let t = t - u * t.dot(&u) + u * (h_t - h_s);
                Isometry3::from_parts(Translation3::from(t), *q)
            });
            std::iter::once(centred).chain(front)
        })
        .collect();
    // Successive halving: every start gets a few coarse iterations, the
    // better half of the survivors gets more, and only `keep` reach the
    // base level. Most starts are hopeless after three iterations.
    let coarse_points = coarse_s.points();
    let mut pool: Vec<(usize, Isometry3<f64>, Fit)> = inits
        .into_iter()
        .enumerate()
        .map(|(k, p)| (k, p, Fit::default()))
        .collect();
    let rounds = [0usize, 3, 4, cfg.iterations.saturating_sub(7).max(1)];
    for (r, &iterations) in rounds.iter().enumerate() {
        pool = pool
            .par_iter()
            .map(|(k, init, _)| {
                if iterations == 0 {
                    // Round 0 only scores the starts as they are.
                    let fit = evaluate_serial(coarse_points, &coarse_t.tree, init, coarse_distance);
                    return (*k, *init, fit);
                }
                let (pose, _) = icp_level(
                    &coarse_source,
                    &coarse_target,
                    init,
                    coarse_distance,
                    iterations,
                    &point_to_plane,
                );
                let fit = evaluate_serial(coarse_points, &coarse_t.tree, &pose, coarse_distance * 0.5);
                (*k, pose, fit)
            })
            .collect();
        rank(&mut pool);
        let survivors = match r {
            0 => pool.len() / 2,
            _ if r + 1 == rounds.len() => cfg.keep,
            _ => pool.len() / 4,
        }
        .max(cfg.keep.max(1));
        pool.truncate(survivors);
    }
    let fine_target = tc.as_target(icp.max_correspondence_distance[1]);
    let fine_source = sc.as_source();
    let mut refined: Vec<(usize, Isometry3<f64>, Fit)> = pool
        .par_iter()
        .map(|(k, pose, _)| {
            let (p, _) = icp_level(
                &fine_source,
                &fine_target,
                pose,
                icp.max_correspondence_distance[1],
                cfg.base_iterations,
                &point_to_plane,
            );
            (*k, p, evaluate_serial(sc.points(), &tc.tree, &p, max_distance))
        })
        .collect();
    rank(&mut refined);
    refined.into_iter().map(|(_, p, f)| (p, f)).collect()
}

/// Best first: fitness, then RMSE, then start index (for determinism).
fn rank(v: &mut [(usize, Isometry3<f64>, Fit)]) {
    v.sort_by(|a, b| {
        b.2.fitness
            .total_cmp(&a.2.fitness)
            .then(a.2.inlier_rmse.total_cmp(&b.2.inlier_rmse))
            .then(a.0.cmp(&b.0))
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_covers_rotations_evenly() {
        let g = rotation_grid(96);
        assert_eq!(g.len(), 96);
        // Every rotation of a coarse probe set is within 60° of some start.
        for probe in rotation_grid(500) {
            let best = g.iter().map(|q| q.angle_to(&probe)).fold(f64::INFINITY, f64::min);
            assert!(best.to_degrees() < 60.0, "{}", best.to_degrees());
        }
    }
}
