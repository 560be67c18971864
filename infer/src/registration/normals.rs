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

use super::neighbors::KdTree;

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
    (0..points.len())
        .into_par_iter()
        .map_init(Vec::new, |nb, i| {
            normal_at(points, tree, config, orientation, i, nb)
        })
        .collect()
}

/// [`estimate_normals`] of point `i` alone; `nb` is scratch space.
pub fn normal_at(
    points: &[[f32; 3]],
    tree: &KdTree,
    config: &NormalConfig,
    orientation: Orientation<'_>,
    i: usize,
    nb: &mut Vec<(usize, f32)>,
) -> [f32; 3] {
    let p = points[i];
    tree.neighbors(&p, config.radius as f32, config.max_neighbors, nb);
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
    let eig = SymmetricEigen::new(cov);
    let mut k = 0;
    for i in 1..3 {
        if eig.eigenvalues[i] < eig.eigenvalues[k] {
            k = i;
        }
    }
    eig.eigenvectors.column(k).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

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
