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
//! What limits it: the table is one plane, so a slide along it and a turn
//! about the vertical are pinned only by the sides of objects that two
//! cameras both see. Those directions are often weak, and there depth
//! noise alone would pull well-calibrated cameras a few millimetres
//! apart; directions carrying under 0.3 % of the strongest's information
//! are left alone. Tested in `tests/real_rig.rs`: generated sessions at
//! 2 mm / 0.3° per camera go from 6.3 mm of disagreement at the table's
//! centre to 2.5 mm; calibrated ones stay within 1 mm.

use mp_library::Pose;
use nalgebra::{Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};

use rayon::prelude::*;

use crate::grid::Grid;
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
const ROUNDS: usize = 6;
/// Largest share of a patch's spread across its plane for it to count as
/// one: depth noise on a 7x7 patch gives about 0.035.
const PLANAR: f64 = 0.06;
/// Lever arm that makes a turn comparable with a shift, metres: about the
/// size of the scene the cameras share.
const LEVER: f64 = 0.1;
/// Directions whose information is below this share of the strongest are
/// left alone.
const WEAK: f64 = 3e-3;
/// Largest offset along a side's surface for a pair on it, metres: about
/// a pixel's footprint at the scene.
const SIDE_LATERAL: f64 = 0.003;

/// A camera's sampled surface points and normals, in its optical frame.
struct Surface {
    points: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
}

fn surface(view: &View, skip: Option<&[bool]>) -> Surface {
    let (w, h) = (view.width, view.height);
    let mut s = Surface {
        points: Vec::new(),
        normals: Vec::new(),
    };
    let cloud: Vec<Option<Point3<f64>>> = (0..w * h)
        .map(|i| {
            if skip.is_some_and(|b| b.get(i) == Some(&true)) {
                None
            } else {
                view.local_point(i)
            }
        })
        .collect();
    let local = |u: usize, v: usize| cloud[v * w + u];
    for v in STRIDE..h.saturating_sub(STRIDE) {
        for u in STRIDE..w.saturating_sub(STRIDE) {
            // Objects densely, the table sparsely: the table's plane alone
            // lets the cameras slide along it. An unmasked scene (not yet
            // split) is all sampled sparsely, as the table is.
            let on_grid = u % STRIDE == 0 && v % STRIDE == 0;
            let id = view.ids[v * w + u];
            if !on_grid && (id == 0 || id == crate::segment::SCENE) {
                continue;
            }
            let Some(p) = local(u, v) else { continue };
            // The normal of the pixel's 7x7 neighbourhood (PCA), without
            // what lies across a silhouette; a patch that is not one plane
            // (a crease, a corner) gives no pair.
            let jump = 0.01 + 0.02 * p.z;
            let mut patch = Vec::with_capacity(49);
            for vv in v.saturating_sub(3)..(v + 4).min(h) {
                for uu in u.saturating_sub(3)..(u + 4).min(w) {
                    if let Some(q) = local(uu, vv).filter(|q| (q.z - p.z).abs() <= jump) {
                        patch.push(q.coords);
                    }
                }
            }
            if patch.len() < 30 {
                continue;
            }
            let mean = patch.iter().sum::<Vector3<f64>>() / patch.len() as f64;
            let cov = patch
                .iter()
                .map(|q| (q - mean) * (q - mean).transpose())
                .sum::<nalgebra::Matrix3<f64>>();
            let eig = cov.symmetric_eigen();
            let k = eig.eigenvalues.imin();
            if eig.eigenvalues[k] > PLANAR * eig.eigenvalues.sum() {
                continue;
            }
            let n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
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

fn exp(x: &Vector6<f64>) -> Pose {
    let w = Vector3::new(x[0], x[1], x[2]);
    Pose::from_parts(
        Translation3::new(x[3], x[4], x[5]),
        UnitQuaternion::from_scaled_axis(w),
    )
}

/// One Jacobi round's state: every camera's points where it now stands.
struct Round<'a> {
    surfaces: &'a [Surface],
    grids: &'a [[Grid; 2]],
    poses: &'a [Pose],
    world: &'a [Placed],
    /// 0: the first rounds' wide reach, 1: the finer one after.
    fine: usize,
}

impl Round<'_> {
    /// Camera `b`'s half step toward the others (a world-side twist).
    fn step(&self, b: usize) -> Vector6<f64> {
        let (pts, nrm) = &self.world[b];
        if pts.is_empty() {
            return Vector6::zeros();
        }
        let centre = Point3::from(pts.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / pts.len() as f64);
        // Normal-space balance: surfaces facing up (the table, tops) and
        // the rest (sides, which pin the slide along the table) weigh the
        // same in total.
        let up = (nrm.iter().filter(|n| n.z.abs() > 0.9).count() as f64 / nrm.len() as f64).clamp(0.05, 0.95);
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        let mut pairs = 0usize;
        for c in 0..self.world.len() {
            if c == b || self.world[c].0.is_empty() {
                continue;
            }
            let grid = &self.grids[c][self.fine];
            let local = &self.surfaces[c].points;
            for (p, n_src) in pts.iter().zip(nrm) {
                let Some(j) = grid.nearest(local, &self.poses[c].inverse_transform_point(p)) else {
                    continue;
                };
                let (q, n) = (self.world[c].0[j], self.world[c].1[j]);
                if n.dot(n_src) < 0.9 {
                    continue;
                }
                let r = (p - q).dot(&n);
                // On a side seen by one camera only, the nearest point of
                // the other lies off to the side, at the rim of what it
                // sees: a pair that would pull the cameras along the
                // table. Pairs on sides must face each other.
                let lateral = ((p - q) - n * r).norm();
                if n.z.abs() <= 0.9 && lateral > SIDE_LATERAL {
                    continue;
                }
                // Huber weight: a few bad pairs must not steer a camera.
                let huber = if r.abs() < 0.002 { 1.0 } else { 0.002 / r.abs() };
                let wgt = huber
                    * if n.z.abs() > 0.9 {
                        0.5 / up
                    } else {
                        0.5 / (1.0 - up)
                    };
                // Turns about the camera's centroid, in units of a turn's
                // motion at LEVER from it, so that turns and shifts compare
                // in the test for weak directions.
                let a = (p - centre) / LEVER;
                let jr = Vector6::new(
                    a.y * n.z - a.z * n.y,
                    a.z * n.x - a.x * n.z,
                    a.x * n.y - a.y * n.x,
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
            return Vector6::zeros();
        }
        // Only along directions the shared surfaces pin down: where the
        // scene says little (a slide along the table when no side is seen
        // by both cameras), the recorded calibration stands.
        let eig = h.symmetric_eigen();
        let top = eig.eigenvalues.max();
        let mut x = Vector6::zeros();
        for k in 0..6 {
            let lambda = eig.eigenvalues[k];
            if lambda > WEAK * top {
                let v = eig.eigenvectors.column(k);
                x -= v * (v.dot(&g) / lambda);
            }
        }
        // Back to a turn about the world origin: a turn w about the centre
        // c is the turn w with the shift c - R c, to first order w × (-c)
        // added to the shift.
        let w = Vector3::new(x[0], x[1], x[2]) / LEVER;
        let shift = Vector3::new(x[3], x[4], x[5]) - w.cross(&centre.coords);
        // Half steps: both cameras of a pair move toward each other.
        0.5 * Vector6::new(w.x, w.y, w.z, shift.x, shift.y, shift.z)
    }
}

/// Refines every view's pose so that the cameras agree on the surfaces they
/// share. Returns the correction applied to each view (world-side), or
/// `None` when there is nothing to align or the corrections look wrong.
pub fn align(views: &mut [View]) -> Option<Vec<Pose>> {
    let bands: Vec<Vec<bool>> = views.iter().map(View::spread_band).collect();
    align_with(views, &bands)
}

/// [`align`], leaving out the pixels `skip[k]` flags in view `k` (none
/// where `skip` is short): a stereo camera's spread edges
/// ([`View::spread_band`]), which would move every side outward.
pub fn align_with(views: &mut [View], skip: &[Vec<bool>]) -> Option<Vec<Pose>> {
    if views.len() < 2 {
        return None;
    }
    let surfaces: Vec<Surface> = views
        .par_iter()
        .enumerate()
        .map(|(k, v)| surface(v, skip.get(k).map(Vec::as_slice)))
        .collect();
    // Grids in each camera's own frame, built once: a camera's points do
    // not move in its frame, only its pose does.
    let grids: Vec<[Grid; 2]> = surfaces
        .par_iter()
        .map(|s| [Grid::new(&s.points, REACH), Grid::new(&s.points, REACH / 2.0)])
        .collect();
    let mut corr = vec![Pose::identity(); views.len()];
    for round in 0..ROUNDS {
        // Jacobi rounds: each camera against the others as they stood.
        let poses: Vec<Pose> = (0..views.len()).map(|b| corr[b] * views[b].pose).collect();
        let world: Vec<Placed> = surfaces
            .iter()
            .zip(&poses)
            .map(|(s, pose)| {
                (
                    s.points.iter().map(|p| pose * p).collect(),
                    s.normals.iter().map(|n| pose * n).collect(),
                )
            })
            .collect();
        let fine = usize::from(round >= 3);
        let ctx = Round {
            surfaces: &surfaces,
            grids: &grids,
            poses: &poses,
            world: &world,
            fine,
        };
        let steps: Vec<Vector6<f64>> = (0..views.len()).into_par_iter().map(|b| ctx.step(b)).collect();
        for (b, x) in steps.iter().enumerate() {
            corr[b] = exp(x) * corr[b];
        }
        // Converged: every camera moved less than a hundredth of a millimetre.
        let still = steps.iter().all(|x| {
            Vector3::new(x[0], x[1], x[2]).norm() * LEVER < 1e-5
                && Vector3::new(x[3], x[4], x[5]).norm() < 1e-5
        });
        if still {
            break;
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
