//! Colored triangle meshes built from primitives, and surface sampling.
//!
//! Colors come from a smooth texture (two crossed sinusoids over a base
//! color) rather than flat paint, because colored ICP needs intensity
//! gradients and real objects have print, labels and shading.

use mp_library::PointCloud;
use nalgebra::{Point3, Vector3};

use crate::Rng;

#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Base color of each triangle.
    pub colors: Vec<[u8; 3]>,
    /// Texture wavelength, metres (0: flat color).
    pub texture: f64,
}

impl Mesh {
    fn push_tri(&mut self, a: Point3<f64>, b: Point3<f64>, c: Point3<f64>, color: [u8; 3]) {
        let base = self.vertices.len() as u32;
        for p in [a, b, c] {
            self.vertices.push([p.x as f32, p.y as f32, p.z as f32]);
        }
        self.triangles.push([base, base + 1, base + 2]);
        self.colors.push(color);
    }

    /// An axis-aligned box, outward-facing triangles.
    pub fn add_box(&mut self, center: [f64; 3], half: [f64; 3], color: [u8; 3]) {
        let c = Vector3::from(center);
        let h = Vector3::from(half);
        let corner = |i: usize| {
            Point3::from(
                c + Vector3::new(
                    if i & 1 == 0 { -h.x } else { h.x },
                    if i & 2 == 0 { -h.y } else { h.y },
                    if i & 4 == 0 { -h.z } else { h.z },
                ),
            )
        };
        // Each face as a quad (a, b, c, d), clockwise seen from outside, so
        // (a, c, b) and (a, d, c) face out.
        let faces = [
            [0, 2, 6, 4], // -x
            [1, 5, 7, 3], // +x
            [0, 4, 5, 1], // -y
            [2, 3, 7, 6], // +y
            [0, 1, 3, 2], // -z
            [4, 6, 7, 5], // +z
        ];
        for f in faces {
            let [a, b, cc, d] = f.map(corner);
            self.push_tri(a, cc, b, color);
            self.push_tri(a, d, cc, color);
        }
    }

    /// A z-aligned closed cylinder.
    pub fn add_cylinder(
        &mut self,
        base_center: [f64; 3],
        radius: f64,
        height: f64,
        segments: usize,
        color: [u8; 3],
    ) {
        let c = Vector3::from(base_center);
        let tau = 2.0 * std::f64::consts::PI;
        let rim = |i: usize, z: f64| {
            let a = tau * i as f64 / segments as f64;
            Point3::from(c + Vector3::new(radius * a.cos(), radius * a.sin(), z))
        };
        let bottom = Point3::from(c);
        let top = Point3::from(c + Vector3::new(0.0, 0.0, height));
        for i in 0..segments {
            let j = (i + 1) % segments;
            let (b0, b1, t0, t1) = (rim(i, 0.0), rim(j, 0.0), rim(i, height), rim(j, height));
            self.push_tri(b0, b1, t1, color);
            self.push_tri(b0, t1, t0, color);
            self.push_tri(bottom, b1, b0, color);
            self.push_tri(top, t0, t1, color);
        }
    }

    /// Appends `other` moved by `pose` (to build parts at any angle from
    /// the axis-aligned primitives).
    pub fn add_mesh(&mut self, other: &Mesh, pose: &mp_library::Pose) {
        let base = self.vertices.len() as u32;
        for v in &other.vertices {
            let p = pose * Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
            self.vertices.push([p.x as f32, p.y as f32, p.z as f32]);
        }
        for t in &other.triangles {
            self.triangles.push([base + t[0], base + t[1], base + t[2]]);
        }
        self.colors.extend_from_slice(&other.colors);
    }

    pub fn area(&self) -> f64 {
        self.triangles.iter().map(|t| self.tri(t).2).sum()
    }

    fn tri(&self, t: &[u32; 3]) -> ([Vector3<f64>; 3], Vector3<f64>, f64) {
        let v = t.map(|i| {
            let p = self.vertices[i as usize];
            Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
        });
        let n = (v[1] - v[0]).cross(&(v[2] - v[0]));
        let area = 0.5 * n.norm();
        (v, n.normalize(), area)
    }

    /// The textured color at a surface point.
    pub fn shade(&self, base: [u8; 3], p: &Vector3<f64>) -> [u8; 3] {
        if self.texture <= 0.0 {
            return base;
        }
        let k = 2.0 * std::f64::consts::PI / self.texture;
        let s = 0.5 + 0.5 * ((k * (p.x + 0.6 * p.z)).sin() * (k * (p.y - 0.4 * p.z) * 0.8).cos());
        let f = 0.45 + 0.55 * s;
        base.map(|c| (c as f64 * f).round().clamp(0.0, 255.0) as u8)
    }

    /// `n` points uniformly distributed over the surface, with colors and
    /// the true (outward) normals.
    pub fn sample(&self, n: usize, rng: &mut Rng) -> PointCloud {
        let tris: Vec<_> = self.triangles.iter().map(|t| self.tri(t)).collect();
        let mut cdf = Vec::with_capacity(tris.len());
        let mut acc = 0.0;
        for t in &tris {
            acc += t.2;
            cdf.push(acc);
        }
        let mut cloud = PointCloud {
            points: Vec::with_capacity(n),
            colors: Some(Vec::with_capacity(n)),
            normals: Some(Vec::with_capacity(n)),
        };
        if tris.is_empty() {
            return cloud;
        }
        for _ in 0..n {
            let x = rng.uniform() * acc;
            let k = cdf.partition_point(|&c| c < x).min(tris.len() - 1);
            let (v, nrm, _) = &tris[k];
            let (mut a, mut b) = (rng.uniform(), rng.uniform());
            if a + b > 1.0 {
                a = 1.0 - a;
                b = 1.0 - b;
            }
            let p = v[0] + (v[1] - v[0]) * a + (v[2] - v[0]) * b;
            cloud.points.push([p.x as f32, p.y as f32, p.z as f32]);
            if let Some(c) = cloud.colors.as_mut() {
                c.push(self.shade(self.colors[k], &p));
            }
            if let Some(ns) = cloud.normals.as_mut() {
                ns.push([nrm.x as f32, nrm.y as f32, nrm.z as f32]);
            }
        }
        cloud
    }
}

/// The procedural test objects, by name.
pub fn shape_names() -> &'static [&'static str] {
    &["mug", "bracket", "drill", "block"]
}

/// A named object, centred near its own origin.
pub fn shape(name: &str) -> Option<Mesh> {
    let mut m = Mesh {
        texture: 0.03,
        ..Default::default()
    };
    match name {
        // A cylinder with a handle set high and a foot: the classic
        // near-symmetric case, where only the handle, the foot and the
        // texture fix the rotation about its axis.
        "mug" => {
            m.add_cylinder([0.0, 0.0, -0.05], 0.04, 0.1, 40, [200, 60, 50]);
            m.add_cylinder([0.0, 0.0, -0.058], 0.03, 0.008, 32, [90, 90, 200]);
            m.add_box([0.052, 0.0, 0.012], [0.012, 0.006, 0.025], [220, 200, 60]);
        }
        // An L of two plates with a rib.
        "bracket" => {
            m.add_box([0.0, 0.0, -0.04], [0.06, 0.04, 0.008], [60, 120, 200]);
            m.add_box([-0.052, 0.0, 0.0], [0.008, 0.04, 0.045], [70, 180, 90]);
            m.add_box([-0.03, 0.025, -0.02], [0.015, 0.006, 0.012], [230, 230, 230]);
        }
        // Stepped body, grip and chuck: no flip maps it onto itself.
        "drill" => {
            m.add_box([0.02, 0.0, 0.03], [0.05, 0.025, 0.03], [240, 170, 30]);
            m.add_box([-0.05, 0.0, 0.04], [0.02, 0.02, 0.02], [200, 120, 30]);
            m.add_box([0.03, 0.0, -0.04], [0.02, 0.02, 0.045], [40, 40, 40]);
            m.add_box([-0.085, 0.0, 0.03], [0.015, 0.012, 0.012], [150, 150, 160]);
        }
        // A 2.5 cm block with a notch: the small-object case.
        "block" => {
            m.add_box([0.0, 0.0, 0.0], [0.0125, 0.0125, 0.0125], [200, 40, 160]);
            m.add_box([0.009, 0.009, 0.0165], [0.004, 0.004, 0.004], [40, 200, 200]);
        }
        _ => return None,
    }
    // Drop degenerate triangles (zero-height cylinders and the like).
    let keep: Vec<usize> = (0..m.triangles.len())
        .filter(|&i| m.tri(&m.triangles[i]).2 > 1e-12)
        .collect();
    m.triangles = keep.iter().map(|&i| m.triangles[i]).collect();
    m.colors = keep.iter().map(|&i| m.colors[i]).collect();
    Some(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_area_and_samples_lie_on_the_surface() {
        let mut m = Mesh::default();
        m.add_box([0.0; 3], [0.01, 0.02, 0.03], [255, 0, 0]);
        let expected = 8.0 * (0.01 * 0.02 + 0.01 * 0.03 + 0.02 * 0.03);
        assert!((m.area() - expected).abs() < 1e-6 * expected);
        let c = m.sample(2000, &mut Rng::new(1));
        for (p, n) in c.points.iter().zip(c.normals.as_ref().unwrap()) {
            // On one of the faces, with the normal of that face pointing out.
            let on = [(0, 0.01), (1, 0.02), (2, 0.03)]
                .iter()
                .any(|&(k, h)| (p[k].abs() - h).abs() < 1e-6 && (n[k] * p[k].signum() - 1.0).abs() < 1e-6);
            assert!(on, "{p:?} {n:?}");
        }
    }

    #[test]
    fn every_named_shape_builds() {
        for name in shape_names() {
            let m = shape(name).unwrap();
            assert!(m.area() > 0.0, "{name}");
        }
        assert!(shape("nope").is_none());
    }
}
