//! Voxel-grid downsampling.
//!
//! One point per occupied voxel at the centroid of its points (not the voxel
//! centre, which would quantise surfaces into stairs), with the mean color
//! and the normalised mean normal. Voxels come out in the order their first
//! point came in, so the result is deterministic and stable under appends.

use std::collections::HashMap;

use crate::PointCloud;

#[derive(Default, Clone, Copy)]
struct Acc {
    p: [f64; 3],
    c: [u32; 3],
    n: [f64; 3],
    count: u32,
}

/// Downsamples `cloud` to one point per `voxel`-sized cube. A non-positive
/// or non-finite `voxel` returns the cloud unchanged; callers validate sizes
/// where a bad one is an error. Non-finite points are dropped.
pub fn voxel_downsample(cloud: &PointCloud, voxel: f64) -> PointCloud {
    if !(voxel.is_finite() && voxel > 0.0) {
        return cloud.clone();
    }
    let inv = 1.0 / voxel;
    let mut index: HashMap<[i64; 3], usize> = HashMap::with_capacity(cloud.len() / 2 + 1);
    let mut accs: Vec<Acc> = Vec::new();
    for (i, p) in cloud.points.iter().enumerate() {
        if !p.iter().all(|c| c.is_finite()) {
            continue;
        }
        let key = [
            (p[0] as f64 * inv).floor() as i64,
            (p[1] as f64 * inv).floor() as i64,
            (p[2] as f64 * inv).floor() as i64,
        ];
        let slot = *index.entry(key).or_insert_with(|| {
            accs.push(Acc::default());
            accs.len() - 1
        });
        let a = &mut accs[slot];
        for (acc, v) in a.p.iter_mut().zip(p) {
            *acc += *v as f64;
        }
        if let Some(c) = &cloud.colors {
            for (acc, v) in a.c.iter_mut().zip(c[i]) {
                *acc += v as u32;
            }
        }
        if let Some(n) = &cloud.normals {
            for (acc, v) in a.n.iter_mut().zip(n[i]) {
                *acc += v as f64;
            }
        }
        a.count += 1;
    }
    let points = accs
        .iter()
        .map(|a| {
            let k = a.count as f64;
            [(a.p[0] / k) as f32, (a.p[1] / k) as f32, (a.p[2] / k) as f32]
        })
        .collect();
    let colors = cloud.colors.as_ref().map(|_| {
        accs.iter()
            .map(|a| {
                let k = a.count;
                [
                    ((a.c[0] + k / 2) / k) as u8,
                    ((a.c[1] + k / 2) / k) as u8,
                    ((a.c[2] + k / 2) / k) as u8,
                ]
            })
            .collect()
    });
    let normals = cloud.normals.as_ref().map(|_| {
        accs.iter()
            .map(|a| {
                let l = (a.n[0] * a.n[0] + a.n[1] * a.n[1] + a.n[2] * a.n[2]).sqrt();
                if l > 0.0 {
                    [(a.n[0] / l) as f32, (a.n[1] / l) as f32, (a.n[2] / l) as f32]
                } else {
                    [0.0, 0.0, 0.0]
                }
            })
            .collect()
    });
    PointCloud {
        points,
        colors,
        normals,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_point_per_voxel_at_the_centroid_with_mean_color() {
        let mut c = PointCloud::from_points(vec![
            [0.001, 0.001, 0.001],
            [0.003, 0.003, 0.003],
            [0.011, 0.001, 0.001],
        ]);
        c.colors = Some(vec![[10, 20, 30], [30, 40, 50], [7, 7, 7]]);
        let d = voxel_downsample(&c, 0.01);
        assert_eq!(d.len(), 2);
        assert!((d.points[0][0] - 0.002).abs() < 1e-7);
        assert_eq!(d.colors.as_ref().unwrap()[0], [20, 30, 40]);
        assert_eq!(d.colors.as_ref().unwrap()[1], [7, 7, 7]);
    }

    #[test]
    fn drops_non_finite_points_and_keeps_order() {
        let c = PointCloud::from_points(vec![[0.5, 0.0, 0.0], [f32::NAN, 0.0, 0.0], [0.0, 0.0, 0.0]]);
        let d = voxel_downsample(&c, 0.1);
        assert_eq!(d.points, vec![[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]]);
    }
}
