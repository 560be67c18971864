//! What a depth camera sees of an object: one side, occluded, noisy, and
//! somewhere else.

use std::collections::HashMap;

use mp_library::{PointCloud, Pose};
use nalgebra::{Translation3, Vector3};

use crate::Rng;

/// The points of `cloud` visible from direction `-view` (the camera looks
/// along `view`): front-facing by their normals and not hidden behind
/// nearer points, using a z-buffer of `cell`-sized pixels.
pub fn partial_view(cloud: &PointCloud, view: &Vector3<f64>, cell: f64) -> PointCloud {
    let d = view.normalize();
    let helper = if d.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = d.cross(&helper).normalize();
    let w = d.cross(&u);
    let normals = cloud.normals.as_deref();
    let mut keys = Vec::with_capacity(cloud.len());
    let mut zbuf: HashMap<(i64, i64), f64> = HashMap::new();
    for p in &cloud.points {
        let v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        let key = (
            (v.dot(&u) / cell).floor() as i64,
            (v.dot(&w) / cell).floor() as i64,
        );
        let z = v.dot(&d);
        let e = zbuf.entry(key).or_insert(f64::INFINITY);
        *e = e.min(z);
        keys.push((key, z));
    }
    let keep: Vec<usize> = (0..cloud.len())
        .filter(|&i| {
            if let Some(ns) = normals {
                let n = ns[i];
                if (n[0] as f64 * d.x + n[1] as f64 * d.y + n[2] as f64 * d.z) > -0.05 {
                    return false;
                }
            }
            let ((a, b), z) = keys[i];
            let mut front = f64::INFINITY;
            for da in -1..=1 {
                for db in -1..=1 {
                    if let Some(&m) = zbuf.get(&(a + da, b + db)) {
                        front = front.min(m);
                    }
                }
            }
            z <= front + 2.0 * cell
        })
        .collect();
    cloud.select(&keep)
}

/// Adds isotropic Gaussian noise of `sigma` metres to every point.
pub fn add_noise(cloud: &mut PointCloud, sigma: f64, rng: &mut Rng) {
    for p in &mut cloud.points {
        for c in p.iter_mut() {
            *c += (sigma * rng.normal()) as f32;
        }
    }
}

/// A pose with a uniform rotation and a translation uniform in the cube of
/// half-width `max_translation`.
pub fn random_pose(rng: &mut Rng, max_translation: f64) -> Pose {
    let t = Vector3::new(
        rng.range(-max_translation, max_translation),
        rng.range(-max_translation, max_translation),
        rng.range(-max_translation, max_translation),
    );
    Pose::from_parts(Translation3::from(t), rng.rotation())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shape;

    #[test]
    fn a_view_keeps_the_near_side_only() {
        let m = shape("bracket").unwrap();
        let full = m.sample(20_000, &mut Rng::new(2));
        let view = partial_view(&full, &Vector3::new(0.0, 0.0, -1.0), 0.002);
        assert!(
            view.len() > 2000 && view.len() < full.len() * 3 / 4,
            "{}",
            view.len()
        );
        // Looking down -z: nothing that faces down survives.
        assert!(view.normals.as_ref().unwrap().iter().all(|n| n[2] > 0.0));
    }
}
