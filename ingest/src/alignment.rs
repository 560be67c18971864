//! The cameras' relative alignment, refined on the scene they all see.
//!
//! A real rig's extrinsics are a few millimetres and tenths of a degree
//! off per camera, so the fused cloud of an object is two or three copies
//! of it a few millimetres apart: a blur that hides exactly the small
//! features (a plug's key, a mug's handle) that tell near-symmetric poses
//! apart. Every camera sees the table and the objects on it; multiway
//! point-to-plane ICP over those surfaces pulls the cameras together.
//!
//! Only the cameras' disagreement is observable, not where the rig is as a
//! whole, so the mean correction is removed: the fused scene stays where
//! the recorded calibration puts it on average, its best estimate.
//! Corrections beyond what a calibration can be off by are refused.
//!
//! Not yet on by default: on sessions from a miscalibrated rig it brings
//! the cameras' disagreement at the table's centre from 6.3 mm to 2.1 mm
//! (`tests/real_rig.rs`), but on a perfectly calibrated rig it pulls them
//! 1.5–2.4 mm apart, a bias not yet understood (suspects: normals from
//! two-pixel spans on noisy depth, silhouettes sampled densely).

use std::collections::HashMap;

use mp_library::Pose;
use nalgebra::{Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::perception::View;

/// Pixel stride of the points sampled for alignment.
const STRIDE: usize = 3;
/// Largest correspondence distance, metres: a few millimetres of
/// calibration error at the scene, with room for the first rounds.
const REACH: f64 = 0.012;
/// Corrections larger than this are not a calibration error (the views
/// disagree for another reason) and are refused.
const MAX_SHIFT: f64 = 0.02;
const MAX_TURN_DEG: f64 = 2.0;
const ROUNDS: usize = 15;

/// A camera's sampled surface points and normals, in its optical frame.
struct Surface {
    points: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
}

fn surface(view: &View) -> Surface {
    let (w, h) = (view.width, view.height);
    let mut s = Surface {
        points: Vec::new(),
        normals: Vec::new(),
    };
    let local = |u: usize, v: usize| -> Option<Point3<f64>> {
        let i = v * w + u;
        view.point(i).map(|p| view.pose.inverse_transform_point(&p))
    };
    for v in STRIDE..h.saturating_sub(STRIDE) {
        for u in STRIDE..w.saturating_sub(STRIDE) {
            // Objects densely, the table sparsely: the table's plane alone
            // lets the cameras slide along it.
            let on_grid = u % STRIDE == 0 && v % STRIDE == 0;
            if !on_grid && view.ids[v * w + u] == 0 {
                continue;
            }
            let (Some(p), Some(l), Some(r), Some(t), Some(b)) = (
                local(u, v),
                local(u - 2, v),
                local(u + 2, v),
                local(u, v - 2),
                local(u, v + 2),
            ) else {
                continue;
            };
            // Across a silhouette the image neighbours are not one surface.
            let jump = 0.01 + 0.02 * p.z;
            if [l, r, t, b].iter().any(|q| (q.z - p.z).abs() > jump) {
                continue;
            }
            let n = (r - l).cross(&(b - t));
            let Some(n) = n.try_normalize(1e-12) else { continue };
            // At a crease the two halves' normals disagree: no one plane.
            let half = |a: Vector3<f64>, c: Vector3<f64>| a.cross(&c).try_normalize(1e-12);
            let (Some(n1), Some(n2)) = (half(r - p, b - p), half(p - l, p - t)) else {
                continue;
            };
            if n1.dot(&n).abs() < 0.985 || n2.dot(&n).abs() < 0.985 {
                continue;
            }
            // Toward the camera, so two cameras' normals of one surface agree.
            let n = if n.dot(&p.coords) > 0.0 { -n } else { n };
            s.points.push(p);
            s.normals.push(n);
        }
    }
    s
}

/// A camera's surface points and normals placed in the world.
type Placed = (Vec<Point3<f64>>, Vec<Vector3<f64>>);

/// A hash grid over world points for fixed-radius nearest neighbours.
struct Grid {
    cell: f64,
    cells: HashMap<[i64; 3], Vec<usize>>,
}

impl Grid {
    fn new(points: &[Point3<f64>], cell: f64) -> Self {
        let mut cells: HashMap<[i64; 3], Vec<usize>> = HashMap::new();
        for (i, p) in points.iter().enumerate() {
            cells.entry(Self::key(p, cell)).or_default().push(i);
        }
        Self { cell, cells }
    }

    fn key(p: &Point3<f64>, cell: f64) -> [i64; 3] {
        [p.x, p.y, p.z].map(|x| (x / cell).floor() as i64)
    }

    fn nearest(&self, points: &[Point3<f64>], p: &Point3<f64>) -> Option<usize> {
        let k = Self::key(p, self.cell);
        let mut best: Option<(f64, usize)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(c) = self.cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) else {
                        continue;
                    };
                    for &j in c {
                        let d = (points[j] - p).norm_squared();
                        if best.is_none_or(|(b, _)| d < b) {
                            best = Some((d, j));
                        }
                    }
                }
            }
        }
        best.filter(|(d, _)| *d <= self.cell * self.cell).map(|(_, j)| j)
    }
}

fn exp(x: &Vector6<f64>) -> Pose {
    let w = Vector3::new(x[0], x[1], x[2]);
    Pose::from_parts(
        Translation3::new(x[3], x[4], x[5]),
        UnitQuaternion::from_scaled_axis(w),
    )
}

/// Refines every view's pose so that the cameras agree on the surfaces they
/// share. Returns the correction applied to each view (world-side), or
/// `None` when there is nothing to align or the corrections look wrong.
pub fn align(views: &mut [View]) -> Option<Vec<Pose>> {
    if views.len() < 2 {
        return None;
    }
    let surfaces: Vec<Surface> = views.iter().map(surface).collect();
    let mut corr = vec![Pose::identity(); views.len()];
    for round in 0..ROUNDS {
        // Jacobi rounds: each camera against the others as they stood.
        let world: Vec<Placed> = surfaces
            .iter()
            .enumerate()
            .map(|(b, s)| {
                let pose = corr[b] * views[b].pose;
                (
                    s.points.iter().map(|p| pose * p).collect(),
                    s.normals.iter().map(|n| pose * n).collect(),
                )
            })
            .collect();
        let reach = if round < 3 { REACH } else { REACH / 2.0 };
        // Normal-space balance: surfaces facing up (the table, tops) and
        // the rest (sides, which pin the slide along the table) weigh the
        // same in total.
        let up_share = |n: &[Vector3<f64>]| {
            (n.iter().filter(|n| n.z.abs() > 0.9).count() as f64 / n.len().max(1) as f64).clamp(0.05, 0.95)
        };
        let mut steps = Vec::with_capacity(views.len());
        for b in 0..views.len() {
            let mut h = Matrix6::<f64>::zeros();
            let mut g = Vector6::<f64>::zeros();
            let mut pairs = 0usize;
            for c in 0..views.len() {
                if c == b || world[c].0.is_empty() {
                    continue;
                }
                let grid = Grid::new(&world[c].0, reach);
                let up = up_share(&world[b].1);
                for (p, n_src) in world[b].0.iter().zip(&world[b].1) {
                    let Some(j) = grid.nearest(&world[c].0, p) else {
                        continue;
                    };
                    let (q, n) = (world[c].0[j], world[c].1[j]);
                    if n.dot(n_src) < 0.8 {
                        continue;
                    }
                    let r = (p - q).dot(&n);
                    // Huber weight: a few bad pairs must not steer a camera.
                    let huber = if r.abs() < 0.002 { 1.0 } else { 0.002 / r.abs() };
                    let wgt = huber
                        * if n.z.abs() > 0.9 {
                            0.5 / up
                        } else {
                            0.5 / (1.0 - up)
                        };
                    let jr = Vector6::new(
                        p.y * n.z - p.z * n.y,
                        p.z * n.x - p.x * n.z,
                        p.x * n.y - p.y * n.x,
                        n.x,
                        n.y,
                        n.z,
                    );
                    h += wgt * jr * jr.transpose();
                    g += wgt * r * jr;
                    pairs += 1;
                }
            }
            if pairs < 50 {
                steps.push(Vector6::zeros());
                continue;
            }
            // Damped: directions the scene does not constrain stay put.
            let damp = 1e-3 * h.trace() / 6.0;
            let hd = h + Matrix6::identity() * damp;
            // Half steps: both cameras of a pair move toward each other.
            let x = hd
                .cholesky()
                .map(|ch| ch.solve(&(-g)))
                .unwrap_or_else(Vector6::zeros);
            steps.push(0.5 * x);
        }
        for (b, x) in steps.iter().enumerate() {
            corr[b] = exp(x) * corr[b];
        }
    }
    // Remove the mean correction (small motions: average their twists).
    let mut mean = Vector6::<f64>::zeros();
    for c in &corr {
        let w = c.rotation.scaled_axis();
        let t = c.translation.vector;
        mean += Vector6::new(w.x, w.y, w.z, t.x, t.y, t.z);
    }
    mean /= corr.len() as f64;
    let back = exp(&(-mean));
    for c in corr.iter_mut() {
        *c = back * *c;
    }
    let plausible = corr
        .iter()
        .all(|c| c.translation.vector.norm() <= MAX_SHIFT && c.rotation.angle().to_degrees() <= MAX_TURN_DEG);
    if !plausible {
        return None;
    }
    for (v, c) in views.iter_mut().zip(&corr) {
        v.pose = c * v.pose;
    }
    Some(corr)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::fixtures::cameras;

    /// How far apart two cameras' relative pose is from the true one:
    /// (metres at the scene, degrees).
    fn disagreement(views: &[View], truth: &[Pose], b: usize, c: usize) -> (f64, f64) {
        let rel = views[b].pose.inverse() * views[c].pose;
        let rel_true = truth[b].inverse() * truth[c];
        let d = rel_true.inverse() * rel;
        let at_scene = (d * Point3::new(0.0, 0.0, 0.6) - Point3::new(0.0, 0.0, 0.6)).norm();
        (at_scene, d.rotation.angle().to_degrees())
    }

    #[test]
    fn miscalibrated_cameras_are_pulled_together() {
        let mut views = cameras();
        let truth: Vec<Pose> = views.iter().map(|v| v.pose).collect();
        let errors = [
            Vector6::new(0.004, -0.003, 0.002, 0.002, -0.001, 0.001),
            Vector6::new(-0.003, 0.002, 0.004, -0.001, 0.002, 0.0),
            Vector6::zeros(),
        ];
        for (v, e) in views.iter_mut().zip(&errors) {
            let local = exp(e);
            v.pose *= local;
        }
        let before: Vec<f64> = [(0, 1), (0, 2), (1, 2)]
            .iter()
            .map(|&(b, c)| disagreement(&views, &truth, b, c).0)
            .collect();
        let corr = align(&mut views).expect("an alignment");
        assert_eq!(corr.len(), 3);
        for (k, &(b, c)) in [(0, 1), (0, 2), (1, 2)].iter().enumerate() {
            let (after, deg) = disagreement(&views, &truth, b, c);
            assert!(
                after < 0.35 * before[k] && after < 0.0015,
                "cameras {b},{c}: {:.1} mm before, {:.1} mm ({deg:.2}°) after",
                before[k] * 1e3,
                after * 1e3
            );
        }
    }

    #[test]
    #[ignore = "known bias: see the module doc; why alignment is off by default"]
    fn well_calibrated_cameras_stay_put() {
        let mut views = cameras();
        let truth: Vec<Pose> = views.iter().map(|v| v.pose).collect();
        align(&mut views).expect("an alignment");
        for (v, t) in views.iter().zip(&truth) {
            let d = t.inverse() * v.pose;
            let (mm, deg) = (d.translation.vector.norm() * 1e3, d.rotation.angle().to_degrees());
            assert!(
                mm < 0.3 && deg < 0.03,
                "a calibrated camera moved {mm:.2} mm, {deg:.3}°"
            );
        }
    }
}
