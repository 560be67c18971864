//! Multi-start ICP over a grid of rotations: the fallback for clouds too
//! small or too featureless for FPFH.
//!
//! A 2-3 cm part gives a few hundred points, and an FPFH radius of five
//! voxels then covers the whole part, so every feature looks alike and
//! RANSAC's guess is a coin toss. Small clouds are exactly where ICP from
//! many starting rotations is cheap, and its basin (some 30°) is wide
//! enough that a grid of ~100 rotations always has one start inside it.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use rayon::prelude::*;

use super::evaluate::{Fit, evaluate_serial};
use super::icp::{IcpConfig, icp_level};
use super::prepared::PreparedCloud;

#[derive(Clone, Debug, PartialEq)]
pub struct MultistartConfig {
    /// Run when the best fitness after RANSAC and ICP is below this.
    /// Default 0.8: on one-sided views against a model, a right answer
    /// scores above 0.9 and RANSAC's wrong ones mostly between 0.5 and 0.9
    /// (measured on `mp-datasets registration-pairs`).
    pub below_fitness: f64,
    /// Always run when the source has fewer points than this at the base
    /// voxel. Default 400.
    pub small_points: usize,
    /// Starting rotations. Default 96.
    pub rotations: usize,
    /// Coarse ICP iterations per start. Default 10.
    pub iterations: usize,
    /// Starts refined further at the base level. Default 4.
    pub keep: usize,
}

impl Default for MultistartConfig {
    fn default() -> Self {
        Self {
            below_fitness: 0.8,
            small_points: 400,
            rotations: 96,
            iterations: 10,
            keep: 4,
        }
    }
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

/// Best pose from the rotation grid, aligning centroids first, judged at
/// the base level with `max_distance`.
pub fn multistart(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    icp: &IcpConfig,
    cfg: &MultistartConfig,
    max_distance: f64,
) -> Option<(Isometry3<f64>, Fit)> {
    let (sc, tc) = (src.level(1), tgt.level(1));
    let cs = src.raw().centroid();
    let ct = tgt.raw().centroid();
    let coarse_s = src.level(0);
    let coarse_t = tgt.level(0);
    let coarse_target = coarse_t.as_target(icp.max_correspondence_distance[0]);
    let coarse_source = coarse_s.as_source();
    let point_to_plane = IcpConfig {
        use_color: false,
        ..icp.clone()
    };
    let grid = rotation_grid(cfg.rotations);
    let mut starts: Vec<(usize, Isometry3<f64>, Fit)> = grid
        .par_iter()
        .enumerate()
        .map(|(k, q)| {
            let init = Isometry3::from_parts(Translation3::from(ct), UnitQuaternion::identity())
                * Isometry3::from_parts(Translation3::identity(), *q)
                * Isometry3::from_parts(Translation3::from(-cs), UnitQuaternion::identity());
            let (pose, _) = icp_level(
                &coarse_source,
                &coarse_target,
                &init,
                icp.max_correspondence_distance[0],
                cfg.iterations,
                &point_to_plane,
            );
            let fit = evaluate_serial(sc.points(), &tc.tree, &pose, max_distance);
            (k, pose, fit)
        })
        .collect();
    starts.sort_by(|a, b| {
        b.2.fitness
            .total_cmp(&a.2.fitness)
            .then(a.2.inlier_rmse.total_cmp(&b.2.inlier_rmse))
            .then(a.0.cmp(&b.0))
    });
    starts.truncate(cfg.keep.max(1));
    let fine_target = tc.as_target(icp.max_correspondence_distance[1]);
    let fine_source = sc.as_source();
    let refined: Vec<(usize, Isometry3<f64>, Fit)> = starts
        .par_iter()
        .map(|(k, pose, _)| {
            let (p, _) = icp_level(
                &fine_source,
                &fine_target,
                pose,
                icp.max_correspondence_distance[1],
                icp.max_iterations[1],
                &point_to_plane,
            );
            (*k, p, evaluate_serial(sc.points(), &tc.tree, &p, max_distance))
        })
        .collect();
    let mut best: Option<(usize, Isometry3<f64>, Fit)> = None;
    for r in refined {
        if best.as_ref().is_none_or(|b| r.2.better_than(&b.2)) {
            best = Some(r);
        }
    }
    best.map(|(_, p, f)| (p, f))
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
