//! Local refinement: colored ICP (Park, Zhou, Koltun 2017) and
//! point-to-plane ICP, by Gauss-Newton on SE(3).
//!
//! Colored ICP minimises `λ·r_G² + (1−λ)·r_C²` per correspondence: the
//! point-to-plane distance, and the difference between the source point's
//! intensity and the target's intensity continued along its tangent plane
//! (a first-order model built from each target point's color gradient).
//! The photometric term is what pins down slides along flat or
//! rotationally symmetric surfaces, where geometry alone has no gradient.

use std::sync::OnceLock;

use nalgebra::{Isometry3, Matrix6, Point3, Vector3, Vector6};
use rayon::prelude::*;

use super::evaluate::CHUNK;
use super::neighbors::{KdTree, Within};
use super::v3;

#[derive(Clone, Debug, PartialEq)]
pub struct IcpConfig {
    /// Correspondence distance per pyramid level (2·voxel, voxel,
    /// voxel/2). Default 1.5× each level's voxel: wide enough for RANSAC's
    /// error at the coarse level, tight enough to reject the background.
    pub max_correspondence_distance: [f64; 3],
    /// Gauss-Newton iterations per level. Default 30, 20, 15.
    pub max_iterations: [usize; 3],
    /// Weight of the geometric term. Default 0.968 (the paper's value).
    pub lambda_geometric: f64,
    /// Stop a level when fitness and RMSE change by less than these.
    /// Default 1e-6 each (Open3D's).
    pub relative_fitness: f64,
    pub relative_rmse: f64,
    /// Use colors when both clouds have them. Default true.
    pub use_color: bool,
    /// Where set, rotations turn about this axis only (the target's
    /// frame; see `level`). Default `None`.
    pub axis: Option<[f64; 3]>,
}

impl IcpConfig {
    pub fn for_voxel(voxel: f64) -> Self {
        Self {
            max_correspondence_distance: [3.0 * voxel, 1.5 * voxel, 0.75 * voxel],
            max_iterations: [30, 20, 15],
            lambda_geometric: 0.968,
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            use_color: true,
            axis: None,
        }
    }
}

/// What ICP needs of the target at one level.
pub struct IcpTarget<'a> {
    pub points: &'a [[f32; 3]],
    pub normals: TargetNormals<'a>,
    pub tree: &'a KdTree,
    /// Intensity in 0..1 and its tangent-plane gradients.
    pub color: Option<(&'a [f32], &'a Gradients)>,
}

/// The target's normals: given, or a pyramid level's, estimated as ICP
/// reaches them.
#[derive(Clone, Copy)]
pub enum TargetNormals<'a> {
    Given(&'a [[f32; 3]]),
    Lazy(&'a super::prepared::Level),
}

impl TargetNormals<'_> {
    #[inline]
    fn get(&self, j: usize) -> [f32; 3] {
        match self {
            TargetNormals::Given(n) => n[j],
            TargetNormals::Lazy(level) => level.normal(j),
        }
    }
}

/// Tangent-plane intensity gradients, each computed the first time ICP
/// matches its point. ICP only ever reads the gradients of the target
/// points some source point lands on (a few thousand of a fine level's
/// tens of thousands), and computing all of them up front was an eighth of
/// a registration's time. Each value is a function of the cloud alone, so
/// which thread computes it first changes nothing.
pub struct Gradients {
    radius: f64,
    max_neighbors: usize,
    values: Vec<OnceLock<[f32; 3]>>,
}

impl Gradients {
    /// Gradients over `radius` (at most `max_neighbors` neighbours) for a
    /// cloud of `len` points.
    pub fn new(len: usize, radius: f64, max_neighbors: usize) -> Self {
        Self {
            radius,
            max_neighbors,
            values: (0..len).map(|_| OnceLock::new()).collect(),
        }
    }

    #[inline]
    fn get(&self, tgt: &IcpTarget<'_>, intensity: &[f32], j: usize) -> [f32; 3] {
        *self.values[j].get_or_init(|| {
            let mut nb = Vec::new();
            gradient_at(
                tgt.points,
                &|i| tgt.normals.get(i),
                intensity,
                tgt.tree,
                self.radius,
                self.max_neighbors,
                j,
                &mut nb,
            )
        })
    }
}

/// What ICP needs of the source at one level.
pub struct IcpSource<'a> {
    pub points: &'a [[f32; 3]],
    pub intensity: Option<&'a [f32]>,
}

/// Gray level of an RGB color, Open3D's `(r+g+b)/3` in 0..1.
pub fn intensity(colors: &[[u8; 3]]) -> Vec<f32> {
    colors
        .iter()
        .map(|c| (c[0] as f32 + c[1] as f32 + c[2] as f32) / (3.0 * 255.0))
        .collect()
}

/// Each target point's intensity gradient in its tangent plane: least
/// squares over the neighbours projected on the plane, with the normal
/// direction constrained to zero (as in the paper and Open3D).
pub fn color_gradients(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    intensity: &[f32],
    tree: &KdTree,
    radius: f64,
    max_neighbors: usize,
) -> Vec<[f32; 3]> {
    (0..points.len())
        .into_par_iter()
        .map_init(Vec::new, |nb, i| {
            gradient_at(
                points,
                &|j| normals[j],
                intensity,
                tree,
                radius,
                max_neighbors,
                i,
                nb,
            )
        })
        .collect()
}

/// [`color_gradients`] of point `i` alone; `nb` is scratch space.
#[allow(clippy::too_many_arguments)]
fn gradient_at(
    points: &[[f32; 3]],
    normal: &dyn Fn(usize) -> [f32; 3],
    intensity: &[f32],
    tree: &KdTree,
    radius: f64,
    max_neighbors: usize,
    i: usize,
    nb: &mut Vec<(usize, f32)>,
) -> [f32; 3] {
    tree.neighbors(&points[i], radius as f32, max_neighbors, nb);
    if nb.len() < 4 {
        return [0.0; 3];
    }
    let p = v3(points[i]);
    let n = v3(normal(i));
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = Vector3::<f64>::zeros();
    for &(j, _) in nb.iter().filter(|n| n.0 != i) {
        let q = v3(points[j]);
        let proj = q - n * (q - p).dot(&n);
        let a = proj - p;
        let b = (intensity[j] - intensity[i]) as f64;
        ata += a * a.transpose();
        atb += a * b;
    }
    let w = (nb.len() - 1) as f64;
    let a = n * w;
    ata += a * a.transpose();
    match ata.cholesky() {
        Some(ch) => {
            let g = ch.solve(&atb);
            [g.x as f32, g.y as f32, g.z as f32]
        }
        None => [0.0; 3],
    }
}

/// Point-to-plane ICP of raw clouds at a single scale, using the target's
/// own normals (for callers that have them, e.g. from a mesh). The full
/// pipeline estimates normals itself; this entry point refuses a target
/// without them rather than guessing.
pub fn refine_point_to_plane(
    source: &mp_library::PointCloud,
    target: &mp_library::PointCloud,
    init: &Isometry3<f64>,
    max_correspondence_distance: f64,
    max_iterations: usize,
) -> Result<(Isometry3<f64>, usize), super::RegistrationError> {
    source.validate("source", 3)?;
    target.validate("target", 3)?;
    let normals = target
        .normals
        .as_deref()
        .ok_or(mp_library::CloudError::MissingNormals { what: "target" })?;
    let tree = KdTree::new(&target.points);
    let tgt = IcpTarget {
        points: &target.points,
        normals: TargetNormals::Given(normals),
        tree: &tree,
        color: None,
    };
    let src = IcpSource {
        points: &source.points,
        intensity: None,
    };
    let cfg = IcpConfig {
        use_color: false,
        ..IcpConfig::for_voxel(max_correspondence_distance)
    };
    Ok(icp_level(
        &src,
        &tgt,
        init,
        max_correspondence_distance,
        max_iterations,
        &cfg,
    ))
}

#[derive(Clone, Copy)]
struct Normal {
    h: Matrix6<f64>,
    g: Vector6<f64>,
    n: usize,
    sq: f64,
}

impl Normal {
    fn zero() -> Self {
        Self {
            h: Matrix6::zeros(),
            g: Vector6::zeros(),
            n: 0,
            sq: 0.0,
        }
    }
    fn add(&mut self, o: &Normal) {
        self.h += o.h;
        self.g += o.g;
        self.n += o.n;
        self.sq += o.sq;
    }
}

#[inline(never)]
fn accumulate(
    src: &IcpSource<'_>,
    tgt: &IcpTarget<'_>,
    near: &Within<'_>,
    pose: &Isometry3<f64>,
    range: std::ops::Range<usize>,
    max2: f64,
    lambda: Option<f64>,
) -> Normal {
    let colored = lambda.is_some();
    let lambda = lambda.unwrap_or(1.0);
    let (sg, sc) = (lambda.sqrt(), (1.0 - lambda).sqrt());
    let mut acc = Normal::zero();
    for i in range {
        let p = (pose * Point3::from(v3(src.points[i]))).coords;
        let Some((j, d2)) = near.nearest(&[p.x as f32, p.y as f32, p.z as f32]) else {
            continue;
        };
        if d2 as f64 > max2 {
            continue;
        }
        let q = v3(tgt.points[j]);
        let n = v3(tgt.normals.get(j));
        acc.n += 1;
        acc.sq += d2 as f64;
        let mut add = |jac: Vector6<f64>, r: f64| {
            acc.h += jac * jac.transpose();
            acc.g += jac * r;
        };
        let rg = (p - q).dot(&n);
        let pn = p.cross(&n);
        let wg = if colored { sg } else { 1.0 };
        add(Vector6::new(pn.x, pn.y, pn.z, n.x, n.y, n.z) * wg, rg * wg);
        if colored && let (Some(si), Some((ti, tg))) = (src.intensity, tgt.color) {
            let grad = v3(tg.get(tgt, ti, j));
            let proj = p - n * (p - q).dot(&n);
            let predicted = ti[j] as f64 + grad.dot(&(proj - q));
            let rc = predicted - si[i] as f64;
            let dd = grad - n * n.dot(&grad);
            let pd = p.cross(&dd);
            add(Vector6::new(pd.x, pd.y, pd.z, dd.x, dd.y, dd.z) * sc, rc * sc);
        }
    }
    acc
}

/// Refines `init` at one level; returns the pose and the iterations run.
pub fn icp_level(
    src: &IcpSource<'_>,
    tgt: &IcpTarget<'_>,
    init: &Isometry3<f64>,
    max_correspondence_distance: f64,
    max_iterations: usize,
    cfg: &IcpConfig,
) -> (Isometry3<f64>, usize) {
    let r = icp_level_tracked(src, tgt, init, max_correspondence_distance, max_iterations, cfg);
    (r.pose, r.iterations)
}

/// What one level of ICP did.
pub struct LevelOutcome {
    pub pose: Isometry3<f64>,
    pub iterations: usize,
    /// Fitness (at this level's correspondence distance) at the start and at
    /// the last linearisation, both free by-products of the iterations.
    pub start_fitness: f64,
    pub end_fitness: f64,
}

/// [`icp_level`], also reporting the fitness before and after.
pub fn icp_level_tracked(
    src: &IcpSource<'_>,
    tgt: &IcpTarget<'_>,
    init: &Isometry3<f64>,
    max_correspondence_distance: f64,
    max_iterations: usize,
    cfg: &IcpConfig,
) -> LevelOutcome {
    let mut start_fitness = f64::NAN;
    let colored = cfg.use_color && src.intensity.is_some() && tgt.color.is_some();
    let max2 = max_correspondence_distance * max_correspondence_distance;
    let mut pose = *init;
    let (mut prev_fit, mut prev_rmse) = (-1.0f64, -1.0f64);
    let n = src.points.len();
    let chunks = n.div_ceil(CHUNK);
    let centroid = super::centre(src.points);
    let radius = src
        .points
        .iter()
        .map(|p| (v3(*p) - centroid).norm())
        .fold(0.0, f64::max);
    // Fetched once per level: the grid lookup takes a lock.
    let near = tgt.tree.within(max2.sqrt() as f32);
    let mut it = 0;
    while it < max_iterations {
        it += 1;
        let parts: Vec<Normal> = (0..chunks)
            .into_par_iter()
            .map(|c| {
                let lambda = colored.then_some(cfg.lambda_geometric);
                accumulate(
                    src,
                    tgt,
                    &near,
                    &pose,
                    c * CHUNK..((c + 1) * CHUNK).min(n),
                    max2,
                    lambda,
                )
            })
            .collect();
        let mut sys = Normal::zero();
        for p in &parts {
            sys.add(p);
        }
        if sys.n < 6 {
            break;
        }
        let fit = sys.n as f64 / n as f64;
        let rmse = (sys.sq / sys.n as f64).sqrt();
        if start_fitness.is_nan() {
            start_fitness = fit;
        }
        if (fit - prev_fit).abs() < cfg.relative_fitness && (rmse - prev_rmse).abs() < cfg.relative_rmse {
            break;
        }
        prev_fit = fit;
        prev_rmse = rmse;
        let axis = cfg.axis.map(|a| Vector3::new(a[0], a[1], a[2]));
        let Some(mut x) = super::level::step(&sys.h, &sys.g, axis.as_ref()) else {
            break;
        };
        if !x.iter().all(|v| v.is_finite()) {
            break;
        }
        // Trust region for the photometric term: its linear model holds only
        // while points move less than the correspondence radius. Without
        // this, a steep color gradient on a small cloud takes one giant step
        // and never comes back (the divergence Open3D's colored ICP is known
        // for). Point-to-plane steps are left free: they must be able to
        // swing far from a coarse multi-start guess.
        let (w, v) = (Vector3::new(x[0], x[1], x[2]), Vector3::new(x[3], x[4], x[5]));
        let c = (pose * Point3::from(centroid)).coords;
        let motion = (w.cross(&c) + v).norm() + w.norm() * radius;
        let limit = 0.5 * max_correspondence_distance;
        if colored && motion > limit {
            x *= limit / motion;
        }
        let delta = Isometry3::new(Vector3::new(x[3], x[4], x[5]), Vector3::new(x[0], x[1], x[2]));
        pose = delta * pose;
        // Converged once a step moves the cloud by less than a micrometre
        // (rotation in radians times the cloud's radius, plus translation).
        if w.norm() * radius.max(1e-3) + v.norm() < 1e-6 {
            break;
        }
    }
    LevelOutcome {
        pose,
        iterations: it,
        start_fitness: if start_fitness.is_nan() {
            0.0
        } else {
            start_fitness
        },
        end_fitness: if prev_fit < 0.0 { 0.0 } else { prev_fit },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradient_of_a_linear_ramp_is_recovered_in_the_plane() {
        let mut pts = Vec::new();
        for i in 0..30 {
            for j in 0..30 {
                pts.push([i as f32 * 0.002, j as f32 * 0.002, 0.0]);
            }
        }
        let normals = vec![[0.0, 0.0, 1.0]; pts.len()];
        // I = 0.2 + 5·x: gradient (5, 0, 0) per metre.
        let inten: Vec<f32> = pts.iter().map(|p| 0.2 + 5.0 * p[0]).collect();
        let tree = KdTree::new(&pts);
        let g = color_gradients(&pts, &normals, &inten, &tree, 0.008, 30);
        let c = g[15 * 30 + 15];
        assert!(
            (c[0] - 5.0).abs() < 0.05 && c[1].abs() < 0.05 && c[2].abs() < 1e-3,
            "{c:?}"
        );
    }
}
