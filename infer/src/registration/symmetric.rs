//! The last refinement: symmetric point-to-plane ICP, optionally with a
//! free scale.
//!
//! One-way ICP (source onto target) is biased whenever the two clouds are
//! not the same surface seen the same way, which is always the case in
//! Match Policy: the observed object is a few percent larger or smaller
//! than the demo's (another instance, another episode's segmentation), and
//! one-way ICP then slides the smaller copy against one side of the larger
//! (a plate ends millimetres off centre). Here every correspondence counts
//! both ways (each source point against the target's tangent plane, each
//! target point against the source's), so the smaller copy is pulled from
//! both sides and ends centred. Pairs whose surfaces face apart (across an
//! edge, where a one-sided view meets faces it never saw) are dropped.
//! A scale about the source's centroid can absorb the size difference too
//! ([`SymmetricConfig`]); the returned pose is rigid.
//!
//! Sums run over fixed chunks added in order: bit-identical on any thread
//! count.

use nalgebra::{Isometry3, Point3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::evaluate::CHUNK;
use super::prepared::Level;
use super::v3;

#[derive(Clone, Debug, PartialEq)]
pub struct SymmetricConfig {
    /// Correspondence distance, metres. Default 1.5·voxel.
    pub max_correspondence_distance: f64,
    /// Gauss-Newton iterations. Default 30.
    pub max_iterations: usize,
    /// How far the scale may go from 1 (either way). Default 0 (rigid):
    /// measured on `../shared/pairs-dev`, a free scale of 0.05 adds plates
    /// at 2°/2 mm but loses as many elsewhere, and on one-sided views it
    /// trades against the translation along the line of sight (the
    /// project's own pairs lose 5 points at 2°/2 mm).
    pub max_scale_change: f64,
    /// The same where the source is seen from several sides (its normals
    /// agree on no one direction). Default 0.05.
    pub max_scale_change_surrounded: f64,
    /// Scale of the Cauchy weight on each residual, metres. Default
    /// 0.375·voxel (1.5 mm, some three times the face noise of a fused
    /// 4 mm cloud): a pair off by more (an edge centroid pulled inside
    /// the part, a corner seen by one cloud only) counts less, and no one
    /// pair can turn a small part.
    pub kernel: f64,
    /// Matched points count only where their normals agree to this cosine
    /// (either sign). Default 0.85 (about 32°): see `compatible`.
    pub min_normal_cos: f64,
    /// Where set, the rotation turns about this axis only (the target's
    /// frame): a pose levelled onto the shared vertical stays level (see
    /// `level`). Default `None`.
    pub axis: Option<[f64; 3]>,
}

impl SymmetricConfig {
    pub fn for_voxel(voxel: f64) -> Self {
        Self {
            max_correspondence_distance: 1.5 * voxel,
            max_iterations: 30,
            max_scale_change: 0.0,
            max_scale_change_surrounded: 0.05,
            kernel: 0.375 * voxel,
            min_normal_cos: 0.85,
            axis: None,
        }
    }
}

/// What the refinement found.
#[derive(Clone, Copy, Debug)]
pub struct SymmetricOutcome {
    /// The rigid part: the source's centroid goes where the scaled fit puts
    /// it, with the fit's rotation.
    pub pose: Isometry3<f64>,
    /// Target size over source size.
    pub scale: f64,
    pub iterations: usize,
}

/// The refinement stops once a step moves no point of the part by more
/// than this, metres: a hundredth of a millimetre, nothing against a 4 mm
/// voxel.
const CONVERGED: f64 = 1e-5;

type M7 = SMatrix<f64, 7, 7>;
type V7 = SVector<f64, 7>;

/// The model: `y = s·R·(x − c) + t`.
#[derive(Clone, Copy)]
struct Similarity {
    r: UnitQuaternion<f64>,
    s: f64,
    t: Vector3<f64>,
    c: Vector3<f64>,
}

impl Similarity {
    #[inline]
    fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * (x - self.c) * self.s + self.t
    }
    #[inline]
    fn invert(&self, y: &Vector3<f64>) -> Vector3<f64> {
        self.r.inverse() * (y - self.t) / self.s + self.c
    }
}

/// Whether two matched points lie on surfaces facing alike (their normals'
/// cosine at least `min_cos`, either sign): where a one-sided view meets
/// the other cloud's unseen faces at an edge, nearest points pair across
/// the edge, and those pairs would drag the view round the corner. At the
/// default 0.85, normals estimated across an edge (leaning some 45°) are
/// left out too.
#[inline]
fn compatible(a: &Vector3<f64>, b: &Vector3<f64>, min_cos: f64) -> bool {
    a.dot(b).abs() >= min_cos
}

/// One correspondence's row: the residual `n·(y − q)` and its Jacobian in
/// (rotation about `t`, translation, log-scale), with the Cauchy weight
/// of scale `kernel` (iteratively reweighted least squares).
#[inline]
fn add_row(
    (h, g): (&mut M7, &mut V7),
    y: &Vector3<f64>,
    q: &Vector3<f64>,
    n: &Vector3<f64>,
    t: &Vector3<f64>,
    kernel: f64,
) {
    let d = y - t;
    let dn = d.cross(n);
    let j = V7::from_column_slice(&[dn.x, dn.y, dn.z, n.x, n.y, n.z, n.dot(&d)]);
    let r = n.dot(&(y - q));
    let u = r / kernel;
    let w = 1.0 / (1.0 + u * u);
    *h += j * j.transpose() * w;
    *g += j * (r * w);
}

/// Refines `init` (source → target). Source points are matched to the
/// planes of `target` (the finer level: precision comes from its
/// surface), and the points of `target_back` (the base level, as many as
/// the source's) to the source's planes.
pub fn refine_symmetric(
    source: &Level,
    target: &Level,
    target_back: &Level,
    init: &Isometry3<f64>,
    cfg: &SymmetricConfig,
) -> SymmetricOutcome {
    let (sp, tp) = (source.points(), target.points());
    let bp = target_back.points();
    let (sn, tn, bn) = (
        source.wide_normals(),
        target.wide_normals(),
        target_back.wide_normals(),
    );
    let n = sp.len();
    if n < 6 || tp.len() < 6 {
        return SymmetricOutcome {
            pose: *init,
            scale: 1.0,
            iterations: 0,
        };
    }
    let c = super::centre(sp);
    let mut m = Similarity {
        r: init.rotation,
        s: 1.0,
        t: init * Point3::from(c) - Point3::origin(),
        c,
    };
    let radius = sp.iter().map(|p| (v3(*p) - c).norm()).fold(0.0, f64::max);
    let d = cfg.max_correspondence_distance;
    // A zero or negative scale would weigh nothing; treat it as no kernel.
    let kernel = if cfg.kernel > 0.0 {
        cfg.kernel
    } else {
        f64::INFINITY
    };
    let (to_target, to_source) = (target.tree.within(d as f32), source.tree.within(d as f32));
    let mut iterations = 0;
    while iterations < cfg.max_iterations {
        iterations += 1;
        let forward: Vec<(M7, V7, usize)> = sp
            .par_chunks(CHUNK)
            .enumerate()
            .map(|(ci, chunk)| {
                let (mut h, mut g, mut k) = (M7::zeros(), V7::zeros(), 0);
                for (off, p) in chunk.iter().enumerate() {
                    let y = m.apply(&v3(*p));
                    if let Some((j, d2)) = to_target.nearest(&[y.x as f32, y.y as f32, y.z as f32])
                        && (d2 as f64) <= d * d
                    {
                        let nt = v3(tn[j]);
                        let ns = m.r * v3(sn[ci * CHUNK + off]);
                        if compatible(&ns, &nt, cfg.min_normal_cos) {
                            add_row((&mut h, &mut g), &y, &v3(tp[j]), &nt, &m.t, kernel);
                            k += 1;
                        }
                    }
                }
                (h, g, k)
            })
            .collect();
        let backward: Vec<(M7, V7, usize)> = bp
            .par_chunks(CHUNK)
            .enumerate()
            .map(|(ci, chunk)| {
                let (mut h, mut g, mut k) = (M7::zeros(), V7::zeros(), 0);
                for (off, q) in chunk.iter().enumerate() {
                    let q = v3(*q);
                    let x = m.invert(&q);
                    if let Some((i, d2)) = to_source.nearest(&[x.x as f32, x.y as f32, x.z as f32])
                        && (d2 as f64) * m.s * m.s <= d * d
                    {
                        let y = m.apply(&v3(sp[i]));
                        let nrm = m.r * v3(sn[i]);
                        if compatible(&nrm, &v3(bn[ci * CHUNK + off]), cfg.min_normal_cos) {
                            add_row((&mut h, &mut g), &y, &q, &nrm, &m.t, kernel);
                            k += 1;
                        }
                    }
                }
                (h, g, k)
            })
            .collect();
        let (mut h, mut g, mut k) = (M7::zeros(), V7::zeros(), 0);
        for (hh, gg, kk) in forward.iter().chain(&backward) {
            h += hh;
            g += gg;
            k += kk;
        }
        if k < 12 {
            break;
        }
        // A light prior on each parameter keeps a degenerate direction (a
        // plane's slide, a sphere's spin) where it is instead of letting
        // rounding move it.
        for i in 0..7 {
            h[(i, i)] += 1e-9 * k as f64;
        }
        let axis = cfg.axis.map(|a| Vector3::new(a[0], a[1], a[2]));
        let Some(x) = super::level::step(&h, &g, axis.as_ref()) else {
            break;
        };
        if !x.iter().all(|v| v.is_finite()) {
            break;
        }
        let w = Vector3::new(x[0], x[1], x[2]);
        let v = Vector3::new(x[3], x[4], x[5]);
        m.r = UnitQuaternion::from_scaled_axis(w) * m.r;
        m.t += v;
        let lo = 1.0 - cfg.max_scale_change;
        let hi = 1.0 + cfg.max_scale_change;
        m.s = (m.s * x[6].exp()).clamp(lo, hi);
        // The step, as the farthest a point of the part moves. A scale
        // held at 1 (a rigid refinement) still gets a proposed step from
        // the solve, which the clamp then drops: it moves nothing, so it
        // does not count (counted, it kept 68 of pairs-dev's 80
        // refinements from ever converging).
        let scale_step = if cfg.max_scale_change > 0.0 {
            x[6].abs()
        } else {
            0.0
        };
        if w.norm() * radius.max(1e-3) + v.norm() + scale_step * radius < CONVERGED {
            break;
        }
    }
    let pose = Isometry3::from_parts(Translation3::from(m.t - m.r * m.c), m.r);
    SymmetricOutcome {
        pose,
        scale: m.s,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::{PreparedCloud, RegistrationConfig};
    use mp_library::{PointCloud, Pose};

    fn bumpy(scale: f32, shift: [f32; 3]) -> PointCloud {
        let mut points = Vec::new();
        for i in -40..=40 {
            for j in -40..=40 {
                let (x, y) = (i as f32 * 0.002, j as f32 * 0.002);
                let z = 0.01 * (25.0 * x).sin() * (18.0 * y).cos();
                points.push([x * scale + shift[0], y * scale + shift[1], z * scale + shift[2]]);
            }
        }
        PointCloud {
            points,
            ..PointCloud::default()
        }
    }

    /// A rigid refinement of a part onto a 3 % larger copy: the solve
    /// proposes a scale step every iteration, which the clamp drops. It
    /// must still converge before the cap, and near the truth.
    #[test]
    fn a_rigid_refinement_converges_though_the_sizes_differ() {
        let cfg = RegistrationConfig::default();
        let prep = |c: &PointCloud| PreparedCloud::new(c, cfg.voxel, &cfg.normals, None, "test").unwrap();
        let (s, t) = (
            prep(&bumpy(1.0, [0.0; 3])),
            prep(&bumpy(1.03, [0.001, -0.0005, 0.0])),
        );
        // Both were moved into their canonical frames; from the source's
        // frame to the target's, the truth is the shift.
        let truth = t.frame().inverse()
            * Pose::from_parts(
                nalgebra::Translation3::new(0.001, -0.0005, 0.0),
                Default::default(),
            )
            * s.frame();
        let rigid = SymmetricConfig {
            max_scale_change: 0.0,
            ..cfg.symmetric.clone()
        };
        let r = refine_symmetric(s.level(1), t.level(1), t.level(1), &truth, &rigid);
        assert!(
            r.iterations < rigid.max_iterations,
            "{} iterations: never converged",
            r.iterations
        );
        let (dt, dr) = mp_library::pose::pose_error(&r.pose, &truth);
        assert!(dt < 1e-3 && dr < 0.5, "{:.2} mm {dr:.2}°", dt * 1e3);
    }
}
