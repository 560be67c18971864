//! A cloud made ready for registration, once.
//!
//! Match Policy registers every observation against every stored demo, so
//! the demo side (downsampling, normals, features, k-d trees, color
//! gradients) must be computed once and reused. A [`PreparedCloud`] holds a
//! three-level pyramid (2·voxel, voxel, voxel/2) and builds each piece the
//! first time a registration asks for it; `OnceLock` makes that safe and
//! deterministic when many registrations share one cloud across threads.

use std::sync::OnceLock;

use rayon::prelude::*;

use mp_library::{PointCloud, Pose, voxel_downsample};
use nalgebra::{Matrix3, Point3, Rotation3, SymmetricEigen, Translation3, UnitQuaternion, Vector3};

use super::RegistrationError;
use super::fpfh::{Feature, FpfhConfig, compute_fpfh};
use super::icp::{Gradients, IcpSource, IcpTarget, TargetNormals, intensity};
use super::neighbors::{BallGrid, KdTree};
use super::normals::{NormalConfig, Orientation, normal_at};

/// `cell`'s value, computed outside the cell while it is empty. A value
/// whose computation forks (rayon) must not be computed inside
/// `get_or_init`: while it waits for its forks, its worker may take up
/// another registration's job that waits on this very cell, or on one
/// that a thread waiting on this cell holds, and neither ever finishes.
/// Computed outside, two threads may compute one value at once; it is the
/// same value (every lazy value here is a deterministic function of the
/// cloud), and the first stored is kept.
fn race_init<T>(cell: &OnceLock<T>, compute: impl FnOnce() -> T) -> &T {
    if let Some(v) = cell.get() {
        return v;
    }
    let v = compute();
    cell.get_or_init(|| v)
}

/// Voxel of each pyramid level, as a multiple of the base voxel.
pub const LEVEL_FACTORS: [f64; 3] = [2.0, 1.0, 0.5];

/// One pyramid level: downsampled points with normals and a k-d tree.
pub struct Level {
    pub voxel: f64,
    /// The downsampled cloud; its normals, if any, are the input's (the
    /// sensor's), used only to orient the estimated ones.
    cloud: PointCloud,
    pub tree: KdTree,
    pub intensity: Option<Vec<f32>>,
    /// Per point, the (averaged) direction toward the camera that saw it,
    /// where the input carried one as a view hint (see
    /// [`PreparedCloud::with_view_hints`]); it orients nothing else.
    seen_from: Option<Vec<[f32; 3]>>,
    seen_normals: OnceLock<Vec<[f32; 3]>>,
    normal_config: NormalConfig,
    /// Where normals point when the input has none (see [`Orientation`]).
    orient_from: OrientFrom,
    /// Each normal is estimated the first time it is asked for: ICP and
    /// color gradients read only the target points some source point lands
    /// on, and estimating all of a fine level's normals up front was a
    /// twelfth of a registration's time. FPFH and the multi-start ask for
    /// all of them ([`Level::normals`]), through the same cells.
    normal_cells: Vec<OnceLock<[f32; 3]>>,
    normal_grid: OnceLock<Option<BallGrid>>,
    normals: OnceLock<Vec<[f32; 3]>>,
    /// The base level's normal radius, for [`Level::wide_normals`].
    base_radius: f64,
    wide_normals: OnceLock<Vec<[f32; 3]>>,
    gradients: OnceLock<Gradients>,
    features: OnceLock<Vec<Feature>>,
    albedo: OnceLock<Option<Vec<f32>>>,
}

#[derive(Clone, Copy)]
enum OrientFrom {
    Toward([f64; 3]),
    AwayFrom([f64; 3]),
}

impl Level {
    pub fn points(&self) -> &[[f32; 3]] {
        &self.cloud.points
    }

    fn orientation(&self) -> Orientation<'_> {
        match (&self.cloud.normals, self.orient_from) {
            (Some(h), _) => Orientation::Hint(h),
            (None, OrientFrom::Toward(v)) => Orientation::Toward(v),
            (None, OrientFrom::AwayFrom(v)) => Orientation::AwayFrom(v),
        }
    }

    /// The ball grid at the normal radius, built on the first normal asked
    /// for. Every normal of the level comes through it (or through the tree
    /// where no grid can be built), whichever pass asks first: the
    /// neighbours' order, and so a normal's last bits, must not depend on
    /// which registration reached a point first.
    fn normal_grid(&self) -> Option<&BallGrid> {
        self.normal_grid
            .get_or_init(|| self.tree.ball_grid(self.normal_config.radius as f32))
            .as_ref()
    }

    fn normal_with(&self, i: usize, nb: &mut Vec<(usize, f32)>) -> [f32; 3] {
        *self.normal_cells[i].get_or_init(|| {
            normal_at(
                self.points(),
                &self.tree,
                self.normal_grid(),
                &self.normal_config,
                self.orientation(),
                i,
                nb,
            )
        })
    }

    /// The (unit, oriented) normal of point `i`.
    #[inline]
    pub fn normal(&self, i: usize) -> [f32; 3] {
        match self.normal_cells[i].get() {
            Some(n) => *n,
            None => self.normal_with(i, &mut Vec::new()),
        }
    }

    /// Every point's normal.
    pub fn normals(&self) -> &[[f32; 3]] {
        race_init::<Vec<_>>(&self.normals, || {
            (0..self.points().len())
                .into_par_iter()
                .map_init(Vec::new, |nb, i| self.normal_with(i, nb))
                .collect()
        })
    }

    /// Whether the level's points carry view hints (see `seen_normals`).
    pub fn has_view_hints(&self) -> bool {
        self.seen_from.is_some()
    }

    /// Every point's normal, turned to the side its camera saw it from
    /// where the cloud carries view hints: the side of the surface that
    /// camera saw empty (see `evaluate::Unseen`). Without hints, the
    /// level's normals (outward for a roughly convex part).
    pub fn seen_normals(&self) -> &[[f32; 3]] {
        let Some(seen) = &self.seen_from else {
            return self.normals();
        };
        race_init::<Vec<_>>(&self.seen_normals, || {
            self.normals()
                .iter()
                .zip(seen)
                .map(|(n, v)| {
                    let d: f32 = (0..3).map(|a| n[a] * v[a]).sum();
                    if d < 0.0 { [-n[0], -n[1], -n[2]] } else { *n }
                })
                .collect()
        })
    }

    /// Every point's normal from a neighbourhood of at least the base
    /// level's radius. At voxel/2 a cloud that arrives voxelised keeps the
    /// base spacing, and the level's own (half) radius holds too few
    /// neighbours for a normal that a point-to-plane residual can lean on;
    /// the features and the coarse ICP keep the level's own normals.
    pub fn wide_normals(&self) -> &[[f32; 3]] {
        if self.normal_config.radius >= self.base_radius {
            return self.normals();
        }
        race_init::<Vec<_>>(&self.wide_normals, || {
            let cfg = NormalConfig {
                radius: self.base_radius,
                ..self.normal_config.clone()
            };
            super::normals::estimate_normals(self.points(), &self.tree, &cfg, self.orientation())
        })
    }

    /// FPFH features at this level (radius scaled from `base` to this
    /// level's voxel).
    pub fn features(&self, base: &FpfhConfig, base_voxel: f64) -> &[Feature] {
        race_init::<Vec<_>>(&self.features, || {
            let s = self.voxel / base_voxel;
            let cfg = FpfhConfig {
                radius: base.radius * s,
                max_neighbors: base.max_neighbors,
            };
            compute_fpfh(self.points(), self.normals(), &self.tree, &cfg)
        })
    }

    /// The intensity with the shading taken out: per cloud, the part of
    /// the gray level that a quadratic function of the normal (light from
    /// fixed directions on a matte surface) explains is removed, and the
    /// rest normalised (mean 0.5, deviation 0.15). Shading stays with the
    /// world's lights while the object turns, so it would pull a
    /// symmetric object to the pose that lines the shading up; a print
    /// moves with the object. `None` without colors, or when the rest is
    /// flat (deviation below 0.04, what shadows and highlights leave on an evenly colored object): an evenly colored object, whose colors
    /// say nothing about its pose.
    pub fn albedo(&self) -> Option<&[f32]> {
        race_init(&self.albedo, || {
            let colors = self.cloud.colors.as_deref()?;
            let raw = super::icp::intensity(colors);
            let normals = self.normals();
            // Shading as a quadratic function of the normal: a
            // clamped Lambertian term and a few lights are close to one.
            let basis = |n: &[f32; 3]| {
                let (x, y, z) = (n[0] as f64, n[1] as f64, n[2] as f64);
                nalgebra::SVector::<f64, 10>::from_column_slice(&[
                    1.0,
                    x,
                    y,
                    z,
                    x * x,
                    y * y,
                    x * y,
                    x * z,
                    y * z,
                    z * z - 1.0 / 3.0,
                ])
            };
            let mut ata = nalgebra::SMatrix::<f64, 10, 10>::identity() * 1e-6;
            let mut atb = nalgebra::SVector::<f64, 10>::zeros();
            for (i, n) in raw.iter().zip(normals) {
                let a = basis(n);
                ata += a * a.transpose();
                atb += a * *i as f64;
            }
            let x = ata.cholesky()?.solve(&atb);
            let rest: Vec<f64> = raw
                .iter()
                .zip(normals)
                .map(|(i, n)| *i as f64 - x.dot(&basis(n)))
                .collect();
            let sd = (rest.iter().map(|r| r * r).sum::<f64>() / rest.len().max(1) as f64).sqrt();
            (sd >= 0.04).then(|| rest.iter().map(|r| (0.5 + 0.15 * r / sd) as f32).collect())
        })
        .as_deref()
    }

    pub fn features_ready(&self) -> bool {
        self.features.get().is_some()
    }

    pub fn as_source(&self) -> IcpSource<'_> {
        IcpSource {
            points: self.points(),
            intensity: self.intensity.as_deref(),
        }
    }

    /// The level as an ICP target; color gradients are computed on first use
    /// with a radius of twice the correspondence distance (Open3D's choice).
    pub fn as_target(&self, max_correspondence_distance: f64) -> IcpTarget<'_> {
        IcpTarget {
            points: self.points(),
            normals: TargetNormals::Lazy(self),
            tree: &self.tree,
            color: self.intensity.as_deref().map(|i| {
                let g = self.gradients.get_or_init(|| {
                    Gradients::new(self.points().len(), 2.0 * max_correspondence_distance, 30)
                });
                (i, g)
            }),
        }
    }
}

/// A validated cloud and its lazily built pyramid.
pub struct PreparedCloud {
    /// Maps the stored (local) coordinates back to the caller's.
    frame: Pose,
    raw: PointCloud,
    voxel: f64,
    normals: NormalConfig,
    viewpoint: Option<[f64; 3]>,
    /// The input's normals are view hints (see `with_view_hints`).
    view_hints: bool,
    levels: [OnceLock<Level>; 3],
}

impl PreparedCloud {
    /// `what` names the cloud in errors ("source", "target").
    pub fn new(
        cloud: &PointCloud,
        voxel: f64,
        normals: &NormalConfig,
        viewpoint: Option<[f64; 3]>,
        what: &'static str,
    ) -> Result<Self, RegistrationError> {
        super::check_voxel(voxel)?;
        cloud.validate(what, 3)?;
        Ok(Self {
            frame: Pose::identity(),
            raw: cloud.clone(),
            voxel,
            normals: normals.clone(),
            viewpoint,
            view_hints: false,
            levels: [OnceLock::new(), OnceLock::new(), OnceLock::new()],
        })
    }

    /// Takes the cloud's normals as view hints (per point, the direction
    /// toward the camera that saw it, as the ingest front end attaches
    /// them) for the score's test of which side of the surface was seen
    /// empty, and for nothing else: the features' normals keep the
    /// orientation rule that clouds without hints (a demo library's)
    /// share, so that both sides' features stay comparable.
    pub fn with_view_hints(mut self) -> Self {
        self.view_hints = self
            .raw
            .normals
            .as_ref()
            .is_some_and(|n| n.len() == self.raw.points.len());
        self
    }

    /// Like [`PreparedCloud::new`], but the cloud is stored in its own
    /// canonical frame (centroid, principal axes with signs fixed by the
    /// third moments), and registrations are mapped back. The voxel grid
    /// then moves with the cloud, so registering a rigidly moved cloud
    /// gives the moved result to rounding: what makes the policy's
    /// predictions follow the scene exactly rather than to within the
    /// grid's ~1-2° (an axis-aligned grid cuts a turned cloud differently).
    pub fn canonical(
        cloud: &PointCloud,
        voxel: f64,
        normals: &NormalConfig,
        what: &'static str,
    ) -> Result<Self, RegistrationError> {
        super::check_voxel(voxel)?;
        cloud.validate(what, 3)?;
        let frame = canonical_frame(cloud);
        let local = in_frame(cloud, &frame);
        let mut p = Self::new(&local, voxel, normals, None, what)?;
        p.frame = frame;
        Ok(p)
    }

    /// The pose of the stored coordinates in the caller's (identity unless
    /// [`PreparedCloud::canonical`]).
    pub fn frame(&self) -> &Pose {
        &self.frame
    }

    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    pub fn raw(&self) -> &PointCloud {
        &self.raw
    }

    pub fn level_ready(&self, k: usize) -> bool {
        self.levels[k].get().is_some()
    }

    /// Pyramid level `k` (0: 2·voxel, 1: voxel, 2: voxel/2).
    pub fn level(&self, k: usize) -> &Level {
        self.levels[k].get_or_init(|| {
            let v = self.voxel * LEVEL_FACTORS[k];
            let mut cloud = voxel_downsample(&self.raw, v);
            let seen_from = if self.view_hints {
                cloud.normals.take()
            } else {
                None
            };
            let tree = KdTree::new(&cloud.points);
            let s = v / self.voxel;
            let cfg = NormalConfig {
                radius: self.normals.radius * s,
                max_neighbors: self.normals.max_neighbors,
            };
            let orient_from = match self.viewpoint {
                Some(v) => OrientFrom::Toward(v),
                None => {
                    let c = self.raw.centroid();
                    OrientFrom::AwayFrom([c.x, c.y, c.z])
                }
            };
            let intensity = cloud.colors.as_deref().map(intensity);
            Level {
                voxel: v,
                normal_cells: (0..cloud.points.len()).map(|_| OnceLock::new()).collect(),
                normal_grid: OnceLock::new(),
                cloud,
                tree,
                intensity,
                seen_from,
                seen_normals: OnceLock::new(),
                normal_config: cfg,
                base_radius: self.normals.radius,
                orient_from,
                normals: OnceLock::new(),
                wide_normals: OnceLock::new(),
                gradients: OnceLock::new(),
                features: OnceLock::new(),
                albedo: OnceLock::new(),
            }
        })
    }
}

/// Centroid and principal axes (largest variance first), each axis signed
/// so that the cloud's third moment along it is positive, right-handed.
/// Every step commutes with a rigid motion of the cloud.
fn canonical_frame(cloud: &PointCloud) -> Pose {
    let c = cloud.centroid();
    let mut cov = Matrix3::<f64>::zeros();
    for p in &cloud.points {
        let d = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - c;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes: Vec<Vector3<f64>> = order
        .iter()
        .map(|&i| eig.eigenvectors.column(i).into_owned())
        .collect();
    for a in axes.iter_mut().take(2) {
        let m3: f64 = cloud
            .points
            .iter()
            .map(|p| {
                (Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - c)
                    .dot(a)
                    .powi(3)
            })
            .sum();
        if m3 < 0.0 {
            *a = -*a;
        }
    }
    let z = axes[0].cross(&axes[1]);
    let r = Matrix3::from_columns(&[axes[0], axes[1], z]);
    let rot = Rotation3::from_matrix_unchecked(r);
    Pose::from_parts(Translation3::from(c), UnitQuaternion::from_rotation_matrix(&rot))
}

/// The cloud's coordinates in `frame` (f64 arithmetic).
fn in_frame(cloud: &PointCloud, frame: &Pose) -> PointCloud {
    let inv = frame.inverse();
    let map = |p: &[f32; 3]| {
        let q = inv * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        [q.x as f32, q.y as f32, q.z as f32]
    };
    let turn = |n: &[f32; 3]| {
        let q = inv.rotation * Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        [q.x as f32, q.y as f32, q.z as f32]
    };
    PointCloud {
        points: cloud.points.iter().map(map).collect(),
        colors: cloud.colors.clone(),
        normals: cloud.normals.as_ref().map(|ns| ns.iter().map(turn).collect()),
    }
}
