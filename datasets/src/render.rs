//! Pinhole RGB-D cameras by ray casting (parry3d's BVH over the scene's
//! triangles), with a depth noise model after Nguyen, Izadi and Lovell
//! (2012): Gaussian noise growing with the square of the distance, and
//! missing readings at depth discontinuities and at random.

use mp_library::Pose;
use nalgebra::{Point3, Vector3};
use parry3d::math::Vec3;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh;
use rayon::prelude::*;

use crate::{Mesh, Rng};

/// One object in the scene: its mesh (object frame), world pose and mask id
/// (0 = background: table, floor).
pub struct Instance<'a> {
    pub mesh: &'a Mesh,
    pub pose: Pose,
    pub id: u16,
}

/// A pinhole camera; `pose` maps its optical frame (z forward, x right,
/// y down) into the world.
#[derive(Clone, Debug)]
pub struct Camera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub pose: Pose,
}

impl Camera {
    /// A camera at `eye` looking at `target`, with a horizontal field of
    /// view of `hfov_deg`.
    pub fn look_at(
        name: &str,
        eye: [f64; 3],
        target: [f64; 3],
        width: u32,
        height: u32,
        hfov_deg: f64,
    ) -> Self {
        let e = Vector3::from(eye);
        let z = (Vector3::from(target) - e).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let r = nalgebra::Rotation3::from_basis_unchecked(&[x, y, z]);
        let fx = width as f64 / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
        let pose = Pose::from_parts(
            nalgebra::Translation3::from(e),
            nalgebra::UnitQuaternion::from_rotation_matrix(&r),
        );
        Self::centred(name, width, height, fx, pose)
    }

    /// Square pixels of focal length `fx` and the principal point at the
    /// image's centre.
    pub fn centred(name: &str, width: u32, height: u32, fx: f64, pose: Pose) -> Self {
        Self {
            name: name.to_owned(),
            width,
            height,
            fx,
            fy: fx,
            cx: width as f64 / 2.0 - 0.5,
            cy: height as f64 / 2.0 - 0.5,
            pose,
        }
    }

    /// Row-major K.
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    pub fn optical_frame(&self) -> String {
        format!("{}_color_optical_frame", self.name)
    }
}

/// One rendered view.
pub struct Frame {
    /// RGB, row-major.
    pub color: Vec<[u8; 3]>,
    /// Metres along the optical axis; 0 = no reading.
    pub depth: Vec<f32>,
    /// Instance id per pixel, 0 = background.
    pub mask: Vec<u16>,
}

/// The table top: a textured square at height `z` (world), mask id 0. Kept
/// out of the triangle BVH and intersected analytically, because one huge
/// pair of triangles under everything ruins the BVH for every ray.
#[derive(Clone, Debug)]
pub struct Floor {
    pub z: f64,
    pub half: f64,
    pub color: [u8; 3],
    pub texture: Mesh,
}

impl Floor {
    pub fn table() -> Self {
        Self {
            z: 0.0,
            half: 0.5,
            color: [150, 140, 125],
            texture: Mesh {
                texture: 0.07,
                ..Default::default()
            },
        }
    }
}

/// The scene's triangles in the world frame, with what each one belongs to.
pub struct SceneMesh<'a> {
    mesh: Option<TriMesh>,
    owner: Vec<(usize, usize)>,
    instances: &'a [Instance<'a>],
    floor: Option<Floor>,
}

impl<'a> SceneMesh<'a> {
    pub fn with_floor(instances: &'a [Instance<'a>], floor: Floor) -> Self {
        let mut s = Self::new(instances);
        s.floor = Some(floor);
        s
    }

    pub fn new(instances: &'a [Instance<'a>]) -> Self {
        let mut vertices = Vec::new();
        let mut indices = Vec::new();
        let mut owner = Vec::new();
        for (k, inst) in instances.iter().enumerate() {
            let base = vertices.len() as u32;
            for v in &inst.mesh.vertices {
                let p = inst.pose * Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                vertices.push(Vec3::new(p.x as f32, p.y as f32, p.z as f32));
            }
            for (t, tri) in inst.mesh.triangles.iter().enumerate() {
                indices.push([base + tri[0], base + tri[1], base + tri[2]]);
                owner.push((k, t));
            }
        }
        let mesh = if indices.is_empty() {
            None
        } else {
            TriMesh::new(vertices, indices).ok()
        };
        Self {
            mesh,
            owner,
            instances,
            floor: None,
        }
    }

    /// Renders `camera`: noise-free when `rng` is `None`.
    pub fn render(&self, camera: &Camera, rng: Option<&mut Rng>) -> Frame {
        self.render_with(camera, rng, false)
    }

    /// Renders `camera`, with depth noise when `rng` is given; `flying`
    /// mixes depths across silhouettes instead of mostly dropping them.
    pub fn render_with(&self, camera: &Camera, rng: Option<&mut Rng>, flying: bool) -> Frame {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let rot = camera.pose.rotation.to_rotation_matrix();
        let origin = camera.pose.translation.vector;
        let light = Vector3::new(0.3, -0.2, 1.0).normalize();
        let rows: Vec<Vec<([u8; 3], f32, u16)>> = (0..h)
            .into_par_iter()
            .map(|v| {
                (0..w)
                    .map(|u| {
                        let d_cam = Vector3::new(
                            (u as f64 - camera.cx) / camera.fx,
                            (v as f64 - camera.cy) / camera.fy,
                            1.0,
                        );
                        let d = rot * d_cam;
                        // The floor first: it bounds how far the BVH must look.
                        let floor_hit = self.floor.as_ref().and_then(|f| {
                            if d.z.abs() < 1e-12 {
                                return None;
                            }
                            let tf = (f.z - origin.z) / d.z;
                            let p = origin + d * tf;
                            (tf > 0.0 && p.x.abs() <= f.half && p.y.abs() <= f.half).then_some((tf, p, f))
                        });
                        let max_t = floor_hit.map_or(5.0, |h| h.0);
                        let ray = Ray::new(
                            Vec3::new(origin.x as f32, origin.y as f32, origin.z as f32),
                            Vec3::new(d.x as f32, d.y as f32, d.z as f32),
                        );
                        let hit = self
                            .mesh
                            .as_ref()
                            .and_then(|m| m.cast_local_ray_and_get_normal(&ray, max_t as f32, true));
                        match hit {
                            Some(hit) => {
                                let t = hit.time_of_impact as f64;
                                let (k, tri) = self.owner[hit.subshape as usize];
                                let inst = &self.instances[k];
                                let p_world = origin + d * t;
                                let local = inst.pose.inverse() * Point3::from(p_world);
                                let base = inst.mesh.colors[tri];
                                let c = inst.mesh.shade(base, &local.coords);
                                let n = Vector3::new(
                                    hit.normal.x as f64,
                                    hit.normal.y as f64,
                                    hit.normal.z as f64,
                                );
                                let lit = 0.35 + 0.65 * n.dot(&light).abs();
                                let c = c.map(|x| (x as f64 * lit).round().clamp(0.0, 255.0) as u8);
                                (c, t as f32, inst.id)
                            }
                            None => match floor_hit {
                                Some((tf, p, f)) => {
                                    let c = f.texture.shade(f.color, &p);
                                    let lit = 0.35 + 0.65 * light.z.abs();
                                    (
                                        c.map(|x| (x as f64 * lit).round().clamp(0.0, 255.0) as u8),
                                        (tf * d_cam.z) as f32,
                                        0,
                                    )
                                }
                                None => ([30, 30, 34], 0.0, 0),
                            },
                        }
                    })
                    .collect()
            })
            .collect();
        let mut frame = Frame {
            color: Vec::with_capacity(w * h),
            depth: Vec::with_capacity(w * h),
            mask: Vec::with_capacity(w * h),
        };
        for row in rows {
            for (c, d, m) in row {
                frame.color.push(c);
                frame.depth.push(d);
                frame.mask.push(m);
            }
        }
        if let Some(rng) = rng {
            add_depth_noise(&mut frame.depth, w, h, rng, flying);
        }
        frame
    }
}

/// Depth-dependent Gaussian noise (σ = 1.2 mm + 1.9 mm·(z − 0.4 m)²/m²),
/// readings lost at discontinuities over 2 cm (70 %) and at random (0.5 %).
/// With `flying`, a pixel at a discontinuity more often returns a depth
/// between the two surfaces (60 %: a point floating in the gap, as
/// time-of-flight and stereo cameras give) than none (20 %).
/// Each row draws from its own stream of `rng`'s seed, so rows run in
/// parallel and the result does not depend on the thread count.
pub fn add_depth_noise(depth: &mut [f32], w: usize, h: usize, rng: &mut Rng, flying: bool) {
    let clean = depth.to_vec();
    let frame_seed = rng.next_u64();
    depth.par_chunks_mut(w).enumerate().take(h).for_each(|(v, row)| {
        let mut rng = Rng::new(frame_seed ^ (v as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        for (u, out) in row.iter_mut().enumerate() {
            let i = v * w + u;
            let z = clean[i];
            if z <= 0.0 {
                continue;
            }
            // The neighbour across the largest jump, if it is a jump.
            let mut across: Option<f32> = None;
            let mut edge = false;
            for (du, dv) in [(0i64, 1i64), (0, -1), (1, 0), (-1, 0)] {
                let (uu, vv) = (u as i64 + du, v as i64 + dv);
                if uu < 0 || vv < 0 || uu >= w as i64 || vv >= h as i64 {
                    continue;
                }
                let n = clean[vv as usize * w + uu as usize];
                if n <= 0.0 || (n - z).abs() > 0.02 {
                    edge = true;
                    if n > 0.0 && across.is_none_or(|a| (n - z).abs() > (a - z).abs()) {
                        across = Some(n);
                    }
                }
            }
            let mut z = z;
            if flying && edge {
                let r = rng.uniform();
                match across {
                    Some(n) if r < 0.6 => z += (n - z) * rng.range(0.1, 0.9) as f32,
                    _ if r < 0.8 => {
                        *out = 0.0;
                        continue;
                    }
                    _ => {}
                }
            } else {
                let drop_p = if edge { 0.7 } else { 0.005 };
                if rng.uniform() < drop_p {
                    *out = 0.0;
                    continue;
                }
            }
            let zf = z as f64;
            let sigma = 0.0012 + 0.0019 * (zf - 0.4).powi(2);
            *out = (zf + sigma * rng.normal()) as f32;
        }
    });
}
