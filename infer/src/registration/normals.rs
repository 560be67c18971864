//! Normal estimation: the smallest principal axis of each point's
//! neighbourhood.
//!
//! FPFH's angles are signed, so two clouds of one object only produce
//! matching features if their normals are oriented the same way. The sign is
//! therefore chosen from something both clouds share: the normals a sensor
//! pipeline already attached (ingest orients them toward the camera that saw
//! the point), else a viewpoint, else "away from the centroid", which is
//! right for the outside of any roughly convex object.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use super::neighbors::{BallGrid, KdTree};

/// Neighbourhood used for normals; defaults from the voxel size.
#[derive(Clone, Debug, PartialEq)]
pub struct NormalConfig {
    /// Search radius, metres. Default 2·voxel: the smallest radius that
    /// holds a ring of neighbours on a voxel-downsampled surface.
    pub radius: f64,
    /// Neighbour cap. Default 30.
    pub max_neighbors: usize,
}

impl NormalConfig {
    pub fn for_voxel(voxel: f64) -> Self {
        Self {
            radius: 2.0 * voxel,
            max_neighbors: 30,
        }
    }
}

/// How to choose each normal's sign.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Orientation<'a> {
    /// Agree with these normals (one per point), e.g. from the sensor.
    Hint(&'a [[f32; 3]]),
    /// Point toward this position (a camera).
    Toward([f64; 3]),
    /// Point away from this position (usually the centroid).
    AwayFrom([f64; 3]),
}

/// Unit normals for `points`. Points with fewer than three neighbours get
/// the direction of the orientation rule itself, so no normal is zero.
pub fn estimate_normals(
    points: &[[f32; 3]],
    tree: &KdTree,
    config: &NormalConfig,
    orientation: Orientation<'_>,
) -> Vec<[f32; 3]> {
    let grid = tree.ball_grid(config.radius as f32);
    (0..points.len())
        .into_par_iter()
        .map_init(Vec::new, |nb, i| {
            normal_at(points, tree, grid.as_ref(), config, orientation, i, nb)
        })
        .collect()
}

/// [`estimate_normals`] of point `i` alone; `nb` is scratch space, `grid`
/// the points' [`BallGrid`] at the normal radius where a pass built one.
pub fn normal_at(
    points: &[[f32; 3]],
    tree: &KdTree,
    grid: Option<&BallGrid>,
    config: &NormalConfig,
    orientation: Orientation<'_>,
    i: usize,
    nb: &mut Vec<(usize, f32)>,
) -> [f32; 3] {
    let p = points[i];
    tree.neighbors_with(grid, &p, config.radius as f32, config.max_neighbors, nb);
    let pv = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let reference = match orientation {
        Orientation::Hint(h) => Vector3::new(h[i][0] as f64, h[i][1] as f64, h[i][2] as f64),
        Orientation::Toward(v) => Vector3::from(v) - pv,
        Orientation::AwayFrom(v) => pv - Vector3::from(v),
    };
    let mut n = if nb.len() >= 3 {
        smallest_axis(points, nb)
    } else {
        reference
    };
    if n.dot(&reference) < 0.0 {
        n = -n;
    }
    let l = n.norm();
    if l > 0.0 && l.is_finite() {
        n /= l;
    } else {
        n = Vector3::z();
    }
    [n.x as f32, n.y as f32, n.z as f32]
}

fn smallest_axis(points: &[[f32; 3]], nb: &[(usize, f32)]) -> Vector3<f64> {
    let mut mean = Vector3::zeros();
    for &(j, _) in nb {
        let q = points[j];
        mean += Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
    }
    mean /= nb.len() as f64;
    let mut cov = Matrix3::zeros();
    for &(j, _) in nb {
        let q = points[j];
        let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - mean;
        cov += d * d.transpose();
    }
    closed_form_axis(&cov).unwrap_or_else(|| iterative_axis(&cov))
}

/// The eigenvector of the smallest eigenvalue, by nalgebra's iterative
/// solver: the reference, and the fallback where the closed form is
/// ill-conditioned.
fn iterative_axis(cov: &Matrix3<f64>) -> Vector3<f64> {
    let eig = SymmetricEigen::new(*cov);
    let mut k = 0;
    for i in 1..3 {
        if eig.eigenvalues[i] < eig.eigenvalues[k] {
            k = i;
        }
    }
    eig.eigenvectors.column(k).into_owned()
}

/// Below this gap between the two smallest eigenvalues (relative to the
/// largest) the smallest axis is left to the iterative solver: the closed
/// form's error grows as the gap closes (an edge's or a line's
/// neighbourhood, where the axis is barely defined at all).
const MIN_RELATIVE_GAP: f64 = 1e-3;

/// The smallest axis in closed form: the eigenvalues from the
/// characteristic cubic (trigonometric solution), the eigenvector as the
/// longest cross product of two rows of `cov − λ I`. Where the gap is wide
/// it agrees with the iterative solver to ~1e-13, so almost every normal
/// (stored as f32) is the same bits, at a fifth of the cost (the solver
/// was a twentieth of a small pair's registration). `None` where the gap
/// is narrow.
fn closed_form_axis(cov: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let scale = cov.amax();
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let a = cov / scale;
    let off = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let q = a.trace() / 3.0;
    let d = [a[(0, 0)] - q, a[(1, 1)] - q, a[(2, 2)] - q];
    let p = ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 2.0 * off) / 6.0).sqrt();
    if p.is_nan() || p <= 0.0 {
        return None;
    }
    let b = (a - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let largest = q + 2.0 * p * phi.cos();
    let smallest = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let middle = 3.0 * q - largest - smallest;
    if middle - smallest < MIN_RELATIVE_GAP * largest.abs().max(f64::MIN_POSITIVE) {
        return None;
    }
    let m = a - Matrix3::identity() * smallest;
    let (r0, r1, r2) = (m.row(0).transpose(), m.row(1).transpose(), m.row(2).transpose());
    let candidates = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = candidates
        .iter()
        .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))?;
    let n = best.norm();
    (n > 0.0 && n.is_finite()).then(|| best / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed form gives the iterative solver's axis (up to sign) on
    /// surface-like neighbourhoods, and declines where the two smallest
    /// eigenvalues meet.
    #[test]
    fn the_closed_form_axis_is_the_iterative_one() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut u = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let (mut used, mut f32_same) = (0, 0);
        for _ in 0..2000 {
            // A noisy patch of a randomly turned plane or bent surface.
            let normal = Vector3::new(u(), u(), u()).normalize();
            let e1 = normal.cross(&Vector3::new(u(), u(), u())).normalize();
            let e2 = normal.cross(&e1);
            let bend = u() * 40.0;
            let noise = u().abs() * 0.2;
            let pts: Vec<[f32; 3]> = (0..30)
                .map(|_| {
                    let (x, y) = (u() * 0.01, u() * 0.01);
                    let p = e1 * x + e2 * y + normal * (bend * x * x + noise * 0.01 * u());
                    [p.x as f32, p.y as f32, p.z as f32]
                })
                .collect();
            let nb: Vec<(usize, f32)> = (0..pts.len()).map(|j| (j, 0.0)).collect();
            let mut mean = Vector3::zeros();
            for q in &pts {
                mean += Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            }
            mean /= pts.len() as f64;
            let mut cov = Matrix3::zeros();
            for q in &pts {
                let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - mean;
                cov += d * d.transpose();
            }
            let reference = iterative_axis(&cov);
            if let Some(fast) = closed_form_axis(&cov) {
                used += 1;
                let fast = if fast.dot(&reference) < 0.0 { -fast } else { fast };
                assert!((fast - reference).norm() < 1e-9, "{fast:?} vs {reference:?}");
                let f = |v: Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
                f32_same += usize::from(f(fast) == f(reference));
            }
            assert!(smallest_axis(&pts, &nb).dot(&reference).abs() > 1.0 - 1e-9);
        }
        assert!(
            used > 1900,
            "the closed form declined {} of 2000 patches",
            2000 - used
        );
        assert!(f32_same * 10 > used * 9, "{f32_same} of {used} the same f32 bits");
        // A line: the two smallest eigenvalues are equal.
        let line = Matrix3::from_diagonal(&Vector3::new(1.0, 1e-12, 1e-12));
        assert!(closed_form_axis(&line).is_none());
        // An isotropic ball.
        assert!(closed_form_axis(&Matrix3::identity()).is_none());
        // Nothing to decompose, or nothing finite.
        assert!(closed_form_axis(&Matrix3::zeros()).is_none());
        assert!(closed_form_axis(&Matrix3::from_element(f64::NAN)).is_none());
        // A diagonal matrix: the axis of its least entry.
        let diagonal = Matrix3::from_diagonal(&Vector3::new(3.0, 0.5, 2.0));
        let axis = closed_form_axis(&diagonal).expect("a wide gap");
        assert!((axis.y.abs() - 1.0).abs() < 1e-12, "{axis:?}");
    }

    #[test]
    fn plane_normals_follow_the_orientation_rule() {
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                pts.push([i as f32 * 0.004, j as f32 * 0.004, 0.0]);
            }
        }
        let tree = KdTree::new(&pts);
        let cfg = NormalConfig::for_voxel(0.004);
        let up = estimate_normals(&pts, &tree, &cfg, Orientation::Toward([0.0, 0.0, 1.0]));
        assert!(up.iter().all(|n| n[2] > 0.999));
        let down = estimate_normals(&pts, &tree, &cfg, Orientation::AwayFrom([0.04, 0.04, 1.0]));
        assert!(down.iter().all(|n| n[2] < -0.999));
        let hint = vec![[0.0, 0.1, -1.0]; pts.len()];
        let h = estimate_normals(&pts, &tree, &cfg, Orientation::Hint(&hint));
        assert!(h.iter().all(|n| n[2] < -0.999));
    }
}
