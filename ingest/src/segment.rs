//! Instances from geometry and colour, for recordings without masks (a
//! robot's own bag records colour, depth, calibration and TF, nothing
//! more). Four stages on the fused, voxelised world-frame cloud:
//!
//! 1. **The supporting plane**, found by RANSAC among planes within 45° of
//!    the world's up (a wall is not a table), refined by least squares on
//!    its inliers. Its tilt is reported, not corrected: a tilted table is
//!    usually a calibration the user should hear about.
//! 2. **The workspace**: what stands on the plane, above its noise and
//!    within 35 cm of it, over the plane's own extent (the floor beyond the
//!    table's edge is below it, a wall beside it is outside).
//! 3. **The gripper's own points**: within a centimetre of its model at
//!    the TCP pose, fingers at their recorded opening.
//! 4. **Instances**: points joined where they are within 1.75 voxels and
//!    their colours agree, so a red cube on a green one, touching, stays
//!    two; fragments too small to be a part go to the instance beside them
//!    or are dropped.
//!
//! Deterministic: the RANSAC draws come from a fixed seed, and instances
//! are numbered by size, then position.

use std::collections::BTreeMap;

use mp_library::{PointCloud, Pose};
use nalgebra::{Matrix3, Point3, Vector3};

use crate::grid::Grid;

/// The instance id every reading of an unmasked camera carries until the
/// fused scene is split.
pub const SCENE: u32 = 0xFFFF_FFFE;

/// How a recording's points are split into instances.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Masks where every camera has one, geometry otherwise.
    #[default]
    Auto,
    /// The recording's instance masks; a camera without one is an error.
    Masks,
    /// Geometry and colour, masks ignored.
    Geometric,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Mode::Auto),
            "masks" => Ok(Mode::Masks),
            "geometric" => Ok(Mode::Geometric),
            _ => Err(format!("segmentation '{s}': expected auto, masks or geometric")),
        }
    }
}

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SegmentError {
    #[error(
        "no supporting plane in view: the best plane within 45° of up holds {inliers} of {points} points (a table must hold a fifth)"
    )]
    NoPlane { inliers: usize, points: usize },
    #[error(
        "segmentation 'masks': camera '{camera}' records no instance mask (looked for /{camera}/mask and /{camera}/segmentation, raw or compressed; name it with the profile's cameras.{camera}.mask, or use --segment geometric)"
    )]
    MasksRequired { camera: String },
}

/// A plane `normal · p = offset`, normal up.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

impl Plane {
    pub fn height(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&p.coords) - self.offset
    }

    /// Degrees between the normal and the world's up.
    pub fn tilt_deg(&self) -> f64 {
        self.normal.z.clamp(-1.0, 1.0).acos().to_degrees()
    }
}

/// One observation split into instances.
#[derive(Clone, Debug)]
pub struct Segmentation {
    pub plane: Plane,
    /// Instance id → its points; ids from 1, largest first.
    pub instances: BTreeMap<u32, PointCloud>,
    /// The points taken for the gripper's own, for a viewer.
    pub gripper: PointCloud,
    /// The points of the supporting plane, for a viewer.
    pub table: PointCloud,
}

/// The gripper at an observation: its model in the TCP frame and the pose.
pub struct GripperAt<'a> {
    pub model: &'a PointCloud,
    pub tcp: Pose,
}

/// A plane inlier is within this of it, or three times the inliers' own
/// spread, whichever is larger (stereo tables are wavy).
const PLANE_TOL: f64 = 0.006;
/// A supporting plane tilted more than this from the world's up is
/// reported.
pub const TILT_WARN_DEG: f64 = 3.0;
/// Nothing taller than this above the plane is a part on the table.
const MAX_HEIGHT: f64 = 0.35;
/// Neighbouring points of one part have nearly the same chromaticity
/// (each channel's share of the sum) and brightnesses within a factor of
/// two: shading (a cube's lit top and its sides) changes the brightness,
/// a part's edge against another part the hue.
const CHROMA_BREAK: f32 = 0.07;
const BRIGHTNESS_BREAK: f32 = 2.0;

/// Whether two points' colours can be one part's.
fn alike(a: [u8; 3], b: [u8; 3]) -> bool {
    let (sa, sb) = (
        a.iter().map(|&x| x as f32).sum::<f32>(),
        b.iter().map(|&x| x as f32).sum::<f32>(),
    );
    // Near black, hue is noise: the channels themselves decide.
    if sa < 60.0 || sb < 60.0 {
        return (0..3).all(|k| (a[k] as i32 - b[k] as i32).abs() < 30);
    }
    let chroma = (0..3).all(|k| (a[k] as f32 / sa - b[k] as f32 / sb).abs() < CHROMA_BREAK);
    chroma && sa.max(sb) / sa.min(sb) < BRIGHTNESS_BREAK
}
/// A flat instance (thinner than this many voxels across the plane's
/// normal) of the table's own colour is table, not a part: a stereo
/// table's far corner off the plane, or a strip of table-coloured pixels
/// that a stereo camera's edge spread lifted to a part's height (on
/// stack-two's red block, where the demo then took it for the placement
/// and the next scene's table corners looked like it).
const FLAT: f64 = 2.0;
/// Table points below which its colour is not judged.
const MIN_TABLE: usize = 30;

/// The per-channel median colour of a cloud, if it has colours.
fn median_colour(c: &PointCloud) -> Option<[u8; 3]> {
    let cols = c.colors.as_ref().filter(|k| !k.is_empty())?;
    let mut out = [0u8; 3];
    for (ch, o) in out.iter_mut().enumerate() {
        let mut v: Vec<u8> = cols.iter().map(|x| x[ch]).collect();
        v.sort_unstable();
        *o = v[v.len() / 2];
    }
    Some(out)
}

/// Fewer points than this is a fragment, not a part.
const MIN_POINTS: usize = 25;
/// Scene points this near the gripper's model are its own.
const GRIPPER_MARGIN: f64 = 0.01;

/// Splits a fused scene (`voxel`-downsampled, world frame) into instances.
pub fn segment(
    scene: &PointCloud,
    gripper: Option<GripperAt<'_>>,
    voxel: f64,
    table_found: Option<Table>,
) -> Result<Segmentation, SegmentError> {
    let pts = crate::grid::points_of(scene);
    let (plane, inlier_tol) = match table_found {
        Some(t) => (t.plane, t.tolerance),
        None => {
            let plane = find_plane(&pts)?;
            (plane, plane_tolerance(&pts, &plane))
        }
    };
    // The plane's extent in its own frame, from its inliers (the views
    // were cropped to it already when the table was found on them).
    let (e1, e2) = plane_axes(&plane.normal);
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let mut table = Vec::new();
    for (i, p) in pts.iter().enumerate() {
        if plane.height(p).abs() <= inlier_tol {
            let (a, b) = (e1.dot(&p.coords), e2.dot(&p.coords));
            lo = [lo[0].min(a), lo[1].min(b)];
            hi = [hi[0].max(a), hi[1].max(b)];
            table.push(i);
        }
    }
    if table_found.is_some() {
        (lo, hi) = ([f64::NEG_INFINITY; 2], [f64::INFINITY; 2]);
    }
    let near_gripper: Vec<bool> = match &gripper {
        Some(g) => {
            let model: Vec<Point3<f64>> = g
                .model
                .points
                .iter()
                .map(|p| g.tcp * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .collect();
            let grid = Grid::new(&model, GRIPPER_MARGIN);
            // Only points in the model's box (and margin) can be near it.
            let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for m in &model {
                for k in 0..3 {
                    lo[k] = lo[k].min(m[k] - GRIPPER_MARGIN);
                    hi[k] = hi[k].max(m[k] + GRIPPER_MARGIN);
                }
            }
            pts.iter()
                .map(|p| (0..3).all(|k| p[k] >= lo[k] && p[k] <= hi[k]) && grid.nearest(&model, p).is_some())
                .collect()
        }
        None => vec![false; pts.len()],
    };
    let mut kept = Vec::new();
    let mut low = Vec::new();
    let mut gripper_pts = Vec::new();
    for (i, p) in pts.iter().enumerate() {
        let h = plane.height(p);
        let (a, b) = (e1.dot(&p.coords), e2.dot(&p.coords));
        let over = a >= lo[0] && a <= hi[0] && b >= lo[1] && b <= hi[1];
        if h > MAX_HEIGHT || !over {
            continue;
        }
        if near_gripper[i] {
            gripper_pts.push(i);
        } else if h > inlier_tol {
            kept.push(i);
        } else if h > 0.0015 {
            low.push(i);
        }
    }
    let above = scene.select(&kept);
    let mut instances = split(&above, voxel, &plane.normal);
    grow_down(&mut instances, &scene.select(&low), voxel);
    let table_cloud = scene.select(&table);
    if let Some(colour) = median_colour(&table_cloud).filter(|_| table_cloud.len() >= MIN_TABLE) {
        let flat_table = |c: &PointCloud| {
            let mut h: Vec<f64> = crate::grid::points_of(c)
                .iter()
                .map(|p| plane.height(p))
                .collect();
            h.sort_by(f64::total_cmp);
            let q = |f: f64| h[((h.len() - 1) as f64 * f).round() as usize];
            !h.is_empty()
                && q(0.98) - q(0.02) < FLAT * voxel
                && median_colour(c).is_some_and(|m| alike(m, colour))
        };
        let kept: Vec<PointCloud> = instances.into_values().filter(|c| !flat_table(c)).collect();
        instances = kept
            .into_iter()
            .enumerate()
            .map(|(k, c)| (k as u32 + 1, c))
            .collect();
    }
    Ok(Segmentation {
        plane,
        instances,
        gripper: scene.select(&gripper_pts),
        table: scene.select(&table),
    })
}

/// The supporting plane found on the views, and its inliers' tolerance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Table {
    pub plane: Plane,
    pub tolerance: f64,
}

/// Readings this near the plane are the table itself, whatever the depth
/// noise: made background before fusion (the band above, up to the
/// plane's tolerance, stays for the parts' feet).
const ON_TABLE: f64 = 0.0015;

/// The workspace before fusion: every view's readings outside the table's
/// extent (2 cm of margin), off its height range or on the table itself
/// are made background, so that the front end's cross-camera checks and
/// the fusion work on what stands on the table, not on the room around
/// (as with masks, where they skip the background). The table is found
/// on a sparse sample of every view's points; without one, nothing is
/// cropped (the split then says why).
pub fn crop_views(views: &mut [crate::perception::View]) -> Option<Table> {
    let mut sample = Vec::new();
    for v in views.iter() {
        for i in (0..v.width * v.height).step_by(5) {
            if v.ids[i] == SCENE {
                sample.extend(v.point(i));
            }
        }
    }
    let plane = find_plane(&sample).ok()?;
    let tol = plane_tolerance(&sample, &plane);
    let (e1, e2) = plane_axes(&plane.normal);
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in sample.iter().filter(|p| plane.height(p).abs() <= tol) {
        let (a, b) = (e1.dot(&p.coords), e2.dot(&p.coords));
        lo = [lo[0].min(a), lo[1].min(b)];
        hi = [hi[0].max(a), hi[1].max(b)];
    }
    const MARGIN: f64 = 0.02;
    for v in views.iter_mut() {
        for i in 0..v.width * v.height {
            if v.ids[i] != SCENE {
                continue;
            }
            let keep = v.point(i).is_some_and(|p| {
                let (h, a, b) = (plane.height(&p), e1.dot(&p.coords), e2.dot(&p.coords));
                h > ON_TABLE
                    && h < MAX_HEIGHT + MARGIN
                    && a > lo[0] - MARGIN
                    && a < hi[0] + MARGIN
                    && b > lo[1] - MARGIN
                    && b < hi[1] + MARGIN
            });
            if !keep {
                v.ids[i] = 0;
            }
        }
    }
    Some(Table {
        plane,
        tolerance: tol,
    })
}

/// A small deterministic generator for the RANSAC draws.
struct SplitMix(u64);

impl SplitMix {
    fn below(&mut self, n: usize) -> usize {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) % n.max(1) as u64) as usize
    }
}

/// RANSAC hypotheses (inliers on a subsample, plane) over `pts`, each
/// normal turned by `orient` and kept where `accept` says.
fn hypotheses(
    pts: &[Point3<f64>],
    orient: impl Fn(Plane) -> Plane,
    accept: impl Fn(&Plane) -> bool,
) -> Vec<(usize, Plane)> {
    let n = pts.len();
    let mut rng = SplitMix(0x5E6_0000);
    let mut out = Vec::new();
    // Counting on a subsample keeps 300 hypotheses cheap on 100k points.
    let stride = (n / 4000).max(1);
    for _ in 0..300 {
        let (a, b, c) = (pts[rng.below(n)], pts[rng.below(n)], pts[rng.below(n)]);
        let Some(normal) = (b - a).cross(&(c - a)).try_normalize(1e-12) else {
            continue;
        };
        let plane = orient(Plane {
            normal,
            offset: normal.dot(&a.coords),
        });
        if !accept(&plane) {
            continue;
        }
        let count = pts
            .iter()
            .step_by(stride)
            .filter(|p| plane.height(p).abs() <= PLANE_TOL)
            .count();
        out.push((count, plane));
    }
    out
}

fn flipped(p: Plane) -> Plane {
    Plane {
        normal: -p.normal,
        offset: -p.offset,
    }
}

/// The camera pose that levels the dominant plane in its view (`points`
/// in the camera's optical frame): the world's z along the plane's normal
/// toward the camera, the plane at z = 0 under the inliers' centre, the
/// world's x along the camera's x as seen on the plane. For captures
/// without a pose (`mp-datasets pack-frames`).
pub fn levelling_pose(points: &[Point3<f64>]) -> Result<Pose, SegmentError> {
    let n = points.len();
    let fail = |inliers| SegmentError::NoPlane { inliers, points: n };
    if n < 3 * MIN_POINTS {
        return Err(fail(0));
    }
    // Normals toward the camera (the origin): offset below zero.
    let toward = |p: Plane| if p.offset > 0.0 { flipped(p) } else { p };
    let best = hypotheses(points, toward, |_| true)
        .into_iter()
        .max_by(|a, b| a.0.cmp(&b.0).then(b.1.offset.total_cmp(&a.1.offset)));
    let Some((_, mut plane)) = best else {
        return Err(fail(0));
    };
    for _ in 0..3 {
        let inl: Vec<&Point3<f64>> = points
            .iter()
            .filter(|p| plane.height(p).abs() <= PLANE_TOL)
            .collect();
        if inl.len() < 3 {
            break;
        }
        plane = fit(&inl).map(toward).unwrap_or(plane);
    }
    let inl: Vec<&Point3<f64>> = points
        .iter()
        .filter(|p| plane.height(p).abs() <= PLANE_TOL)
        .collect();
    if inl.len() * 5 < n {
        return Err(fail(inl.len()));
    }
    let centre = inl.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / inl.len() as f64;
    let z = plane.normal;
    let x = (Vector3::x() - z * z.x)
        .try_normalize(1e-9)
        .unwrap_or_else(|| plane_axes(&z).0);
    let y = z.cross(&x);
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    let rotation =
        nalgebra::UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(r));
    let foot = centre - z * plane.height(&Point3::from(centre));
    let t = -(rotation * foot);
    Ok(Pose::from_parts(nalgebra::Translation3::from(t), rotation))
}

fn find_plane(pts: &[Point3<f64>]) -> Result<Plane, SegmentError> {
    let n = pts.len();
    let fail = |inliers| SegmentError::NoPlane { inliers, points: n };
    if n < 3 * MIN_POINTS {
        return Err(fail(0));
    }
    let up_cos = 45f64.to_radians().cos();
    let up = |p: Plane| if p.normal.z < 0.0 { flipped(p) } else { p };
    let hypotheses = hypotheses(pts, up, |p| p.normal.z >= up_cos);
    // The table, not the floor beyond it: of the planes holding at least
    // a third of the best one's points, the highest.
    let most = hypotheses.iter().map(|h| h.0).max().unwrap_or(0);
    let Some(&(_, mut plane)) = hypotheses
        .iter()
        .filter(|h| h.0 * 3 >= most && h.0 > 0)
        .max_by(|a, b| a.1.offset.total_cmp(&b.1.offset).then(a.0.cmp(&b.0)))
    else {
        return Err(fail(0));
    };
    for _ in 0..3 {
        let inl: Vec<&Point3<f64>> = pts
            .iter()
            .filter(|p| plane.height(p).abs() <= PLANE_TOL)
            .collect();
        if inl.len() < 3 {
            break;
        }
        plane = fit(&inl).unwrap_or(plane);
    }
    let inliers = pts.iter().filter(|p| plane.height(p).abs() <= PLANE_TOL).count();
    if inliers * 5 < n {
        return Err(fail(inliers));
    }
    Ok(plane)
}

/// The least-squares plane through `pts` (normal up).
fn fit(pts: &[&Point3<f64>]) -> Option<Plane> {
    let c = pts.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / pts.len() as f64;
    let mut cov = Matrix3::zeros();
    for p in pts {
        let d = p.coords - c;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut normal: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    if normal.z < 0.0 {
        normal = -normal;
    }
    Some(Plane {
        normal,
        offset: normal.dot(&c),
    })
}

/// Three times the robust spread of the inliers' heights, at least the
/// voxel's worth of clean depth (3 mm), at most [`PLANE_TOL`] plus a bit.
fn plane_tolerance(pts: &[Point3<f64>], plane: &Plane) -> f64 {
    let mut h: Vec<f64> = pts
        .iter()
        .map(|p| plane.height(p))
        .filter(|h| h.abs() <= PLANE_TOL)
        .map(f64::abs)
        .collect();
    if h.is_empty() {
        return PLANE_TOL;
    }
    h.sort_by(f64::total_cmp);
    let mad = h[h.len() / 2];
    (3.0 * 1.4826 * mad).clamp(0.003, 0.008)
}

fn plane_axes(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let seed = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = n.cross(&seed).normalize();
    (e1, n.cross(&e1))
}

/// Connected components of `cloud` over neighbours within 1.75 voxels
/// whose colours agree; fragments under [`MIN_POINTS`] join the instance
/// they touch, else are dropped. Ids from 1, largest first.
pub fn split(cloud: &PointCloud, voxel: f64, up: &Vector3<f64>) -> BTreeMap<u32, PointCloud> {
    let pts = crate::grid::points_of(cloud);
    let n = pts.len();
    let grid = Grid::new(&pts, 1.75 * voxel);
    let tilt = surface_tilt(&pts, &grid, up);
    let same = |i: usize, j: usize| {
        let colour = match &cloud.colors {
            Some(c) => alike(c[i], c[j]),
            None => true,
        };
        colour && !support_crease(&pts, &tilt, i, j, up, voxel)
    };
    let mut label = vec![usize::MAX; n];
    let mut sizes: Vec<usize> = Vec::new();
    for seed in 0..n {
        if label[seed] != usize::MAX {
            continue;
        }
        let comp = sizes.len();
        label[seed] = comp;
        let mut stack = vec![seed];
        let mut size = 0;
        while let Some(i) = stack.pop() {
            size += 1;
            for j in grid.within(&pts, &pts[i]) {
                if label[j] == usize::MAX && same(i, j) {
                    label[j] = comp;
                    stack.push(j);
                }
            }
        }
        sizes.push(size);
    }
    merge_attached(&pts, &grid, &mut label, &mut sizes, voxel, up);
    // Fragments join the large component most of their neighbours are in
    // (colour ignored: shading and mixed pixels at a part's edges).
    let big = |c: usize| sizes[c] >= MIN_POINTS;
    let mut final_label = label.clone();
    for i in 0..n {
        if big(label[i]) {
            continue;
        }
        let mut votes: BTreeMap<usize, usize> = BTreeMap::new();
        for j in grid.within(&pts, &pts[i]) {
            if big(label[j]) {
                *votes.entry(label[j]).or_default() += 1;
            }
        }
        final_label[i] = votes
            .into_iter()
            .max_by_key(|&(c, k)| (k, std::cmp::Reverse(c)))
            .map_or(usize::MAX, |(c, _)| c);
    }
    let mut members: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, &c) in final_label.iter().enumerate() {
        if c != usize::MAX {
            members.entry(c).or_default().push(i);
        }
    }
    let mut parts: Vec<PointCloud> = members
        .into_values()
        .filter(|m| m.len() >= MIN_POINTS)
        .map(|m| cloud.select(&m))
        .collect();
    parts.sort_by(|a, b| {
        b.len().cmp(&a.len()).then_with(|| {
            let (ca, cb) = (a.centroid(), b.centroid());
            ca.x.total_cmp(&cb.x).then(ca.y.total_cmp(&cb.y))
        })
    });
    parts
        .into_iter()
        .enumerate()
        .map(|(k, c)| (k as u32 + 1, c))
        .collect()
}

/// Per point, `|n · up|` of its surface's normal (PCA of its neighbours
/// in `grid`), `None` where too few neighbours say.
fn surface_tilt(pts: &[Point3<f64>], grid: &Grid, up: &Vector3<f64>) -> Vec<Option<f64>> {
    pts.iter()
        .map(|p| {
            let near: Vec<&Point3<f64>> = grid.within(pts, p).map(|j| &pts[j]).collect();
            if near.len() < 6 {
                return None;
            }
            let mean = near.iter().map(|q| q.coords).sum::<Vector3<f64>>() / near.len() as f64;
            let cov = near
                .iter()
                .map(|q| (q.coords - mean) * (q.coords - mean).transpose())
                .sum::<nalgebra::Matrix3<f64>>();
            let eig = cov.symmetric_eigen();
            let k = eig.eigenvalues.imin();
            Some(eig.eigenvectors.column(k).dot(up).abs())
        })
        .collect()
}

/// `|n · up|` above which a surface faces up (within about 40°), and
/// below which it is a side (within about 37° of the horizontal).
const FACING_UP: f64 = 0.75;
const SIDEWAYS: f64 = 0.6;

/// Whether neighbours `i` and `j` of one colour straddle a support crease:
/// the lower on a surface facing up, the higher on a side above it, as
/// where a white mug's wall stands on a white plate. A part's own convex
/// edge (a cube's top meeting its sides) has the surface facing up above
/// the side, and is no crease; nor is a part's own floor, whose walls
/// meet it at its height (a tray's, a mug's inside). Normals at a crease
/// are its two sides' mixed, hence the loose bounds.
fn support_crease(
    pts: &[Point3<f64>],
    tilt: &[Option<f64>],
    i: usize,
    j: usize,
    up: &Vector3<f64>,
    voxel: f64,
) -> bool {
    let (Some(ti), Some(tj)) = (tilt[i], tilt[j]) else {
        return false;
    };
    let (hi, hj) = (up.dot(&pts[i].coords), up.dot(&pts[j].coords));
    let under = |t_low: f64, h_low: f64, t_high: f64, h_high: f64| {
        t_low > FACING_UP && t_high < SIDEWAYS && h_high > h_low + 0.25 * voxel
    };
    under(ti, hi, tj, hj) || under(tj, hj, ti, hi)
}

/// Gives each instance back its foot: the points within the plane's noise
/// (a mug's lowest ring, most of a coaster) that touch it, a neighbour at
/// a time for at most three voxels, where their colour agrees with the
/// neighbour's (the table's does not, or it would be one part).
fn grow_down(instances: &mut BTreeMap<u32, PointCloud>, low: &PointCloud, voxel: f64) {
    if low.is_empty() || instances.is_empty() || low.colors.is_none() {
        return;
    }
    let lp = crate::grid::points_of(low);
    let grid = Grid::new(&lp, 1.75 * voxel);
    let lc = low.colors.as_deref().unwrap_or(&[]);
    let agree = alike;
    let mut owner: Vec<Option<u32>> = vec![None; lp.len()];
    // Breadth first from every instance at once, a voxel's step at a time,
    // so a point between two goes to the one that reaches it in fewer
    // steps (ties to the lower id).
    let mut front: Vec<(usize, u32, [u8; 3])> = Vec::new();
    let mut seeds: Vec<(Point3<f64>, u32, [u8; 3])> = Vec::new();
    for (&id, c) in instances.iter() {
        let Some(cols) = &c.colors else { continue };
        for (p, col) in c.points.iter().zip(cols) {
            seeds.push((Point3::new(p[0] as f64, p[1] as f64, p[2] as f64), id, *col));
        }
    }
    for (p, id, col) in &seeds {
        for j in grid.within(&lp, p) {
            if owner[j].is_none() && agree(*col, lc[j]) {
                owner[j] = Some(*id);
                front.push((j, *id, lc[j]));
            }
        }
    }
    for _ in 1..3 {
        let mut next = Vec::new();
        for (i, id, col) in &front {
            for j in grid.within(&lp, &lp[*i]) {
                if owner[j].is_none() && agree(*col, lc[j]) {
                    owner[j] = Some(*id);
                    next.push((j, *id, lc[j]));
                }
            }
        }
        front = next;
    }
    for (&id, c) in instances.iter_mut() {
        let mine: Vec<usize> = (0..lp.len()).filter(|&j| owner[j] == Some(id)).collect();
        if !mine.is_empty() {
            c.extend(&low.select(&mine));
        }
    }
}

/// Joins colour components that touch other than by one resting on the
/// other: a two-coloured mug's handle meets its body along a side, a red
/// cube meets the green one it stands on along its own bottom face. The
/// boundary between two components (points with a neighbour in the other)
/// is a support when it is flat (a 10-90 % height spread under 2.5 voxels)
/// and at the upper component's foot (within 2.5 voxels of its lowest
/// point); any other contact is one part's.
fn merge_attached(
    pts: &[Point3<f64>],
    grid: &Grid,
    label: &mut [usize],
    sizes: &mut [usize],
    voxel: f64,
    up: &Vector3<f64>,
) {
    let k = sizes.len();
    if k < 2 {
        return;
    }
    let mut lowest = vec![f64::INFINITY; k];
    for (i, p) in pts.iter().enumerate() {
        lowest[label[i]] = lowest[label[i]].min(up.dot(&p.coords));
    }
    let mut boundary: BTreeMap<(usize, usize), Vec<f64>> = BTreeMap::new();
    for (i, p) in pts.iter().enumerate() {
        let a = label[i];
        let mut seen = std::collections::BTreeSet::new();
        for j in grid.within(pts, p) {
            let b = label[j];
            if b != a && seen.insert(b) {
                boundary
                    .entry((a.min(b), a.max(b)))
                    .or_default()
                    .push(up.dot(&p.coords));
            }
        }
    }
    let mut parent: Vec<usize> = (0..k).collect();
    fn root(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    for ((a, b), mut z) in boundary {
        if z.len() < 3 {
            continue;
        }
        z.sort_by(f64::total_cmp);
        let q = |f: f64| z[((z.len() - 1) as f64 * f).round() as usize];
        // The neighbour radius alone lets a resting part's lowest side
        // points (up to 1.75 voxels above the contact) into its boundary.
        let flat = q(0.9) - q(0.1) < 2.5 * voxel;
        let foot = q(0.5) < lowest[a].max(lowest[b]) + 2.5 * voxel;
        if !(flat && foot) {
            let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
            if ra != rb {
                parent[ra.max(rb)] = ra.min(rb);
            }
        }
    }
    for l in label.iter_mut() {
        *l = root(&mut parent, *l);
    }
    sizes.iter_mut().for_each(|s| *s = 0);
    for &l in label.iter() {
        sizes[l] += 1;
    }
}

/// Keeps an instance's id from one observation to the next while it has
/// not moved: each new instance takes the id of the previous one whose
/// centroid is within 1.5 cm and whose size is within a third of its own;
/// the others get fresh ids above every id seen.
pub fn carry_ids(
    previous: &BTreeMap<u32, PointCloud>,
    now: BTreeMap<u32, PointCloud>,
) -> BTreeMap<u32, PointCloud> {
    let mut next = previous.keys().max().map_or(1, |m| m + 1);
    let mut taken = std::collections::BTreeSet::new();
    let mut out = BTreeMap::new();
    for (_, c) in now {
        let cc = c.centroid();
        let n = c.len() as f64;
        let same = previous
            .iter()
            .filter(|(id, p)| {
                !taken.contains(*id)
                    && (p.centroid() - cc).norm() < 0.015
                    && (p.len() as f64 - n).abs() <= n.max(p.len() as f64) / 3.0
            })
            .min_by(|a, b| {
                (a.1.centroid() - cc)
                    .norm()
                    .total_cmp(&(b.1.centroid() - cc).norm())
            })
            .map(|(id, _)| *id);
        let id = same.unwrap_or_else(|| {
            next += 1;
            next - 1
        });
        taken.insert(id);
        out.insert(id, c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 40 × 40 cm table (grey) at z = 0.1, and on it `boxes`: (centre
    /// x, y; half-size; height of its base; colour).
    fn scene(boxes: &[([f64; 2], f64, f64, [u8; 3])]) -> PointCloud {
        let s = 0.004;
        let mut pts = Vec::new();
        let mut col = Vec::new();
        for i in 0..100 {
            for j in 0..100 {
                pts.push([-0.2 + i as f32 * s as f32, -0.2 + j as f32 * s as f32, 0.1]);
                col.push([120, 120, 120]);
            }
        }
        for &(c, h, base, rgb) in boxes {
            let n = (2.0 * h / s).round() as i32;
            for i in 0..=n {
                for j in 0..=n {
                    for k in 0..=n {
                        let on = i == 0 || j == 0 || k == n || i == n || j == n;
                        if !on {
                            continue;
                        }
                        pts.push([
                            (c[0] - h + i as f64 * s) as f32,
                            (c[1] - h + j as f64 * s) as f32,
                            (0.1 + base + k as f64 * s) as f32,
                        ]);
                        col.push(rgb);
                    }
                }
            }
        }
        let mut c = PointCloud::from_points(pts);
        c.colors = Some(col);
        c
    }

    #[test]
    fn flat_pieces_of_the_tables_colour_are_table_and_a_flat_part_is_not() {
        // A green cube; beside its top edge a strip of the table's colour
        // at the cube's height (a stereo edge spread); a table-coloured
        // patch 12 mm up in a corner (a wavy table's far end); and a blue
        // tile as flat as both, 8-12 mm up.
        let mut c = scene(&[([0.0, 0.0], 0.02, 0.004, [30, 160, 40])]);
        let mut add = |x0: f64, y0: f64, nx: usize, ny: usize, zs: &[f64], rgb: [u8; 3]| {
            for &z in zs {
                for i in 0..nx {
                    for j in 0..ny {
                        c.points.push([
                            (x0 + i as f64 * 0.004) as f32,
                            (y0 + j as f64 * 0.004) as f32,
                            z as f32,
                        ]);
                        if let Some(k) = c.colors.as_mut() {
                            k.push(rgb);
                        }
                    }
                }
            }
        };
        add(-0.02, 0.026, 11, 3, &[0.146], [120, 120, 120]);
        add(0.14, 0.14, 10, 10, &[0.112], [120, 120, 120]);
        add(-0.16, -0.16, 10, 10, &[0.108, 0.112], [40, 60, 200]);
        let s = segment(&c, None, 0.004, None).expect("a plane");
        let colours: Vec<[u8; 3]> = s.instances.values().filter_map(median_colour).collect();
        assert_eq!(colours.len(), 2, "{colours:?}");
        assert!(
            colours.contains(&[30, 160, 40]) && colours.contains(&[40, 60, 200]),
            "{colours:?}"
        );
        // Without colour there is no table colour to judge by: the cube
        // (with the strip it touches), the patch and the tile all stay.
        let mut bare = c.clone();
        bare.colors = None;
        let s = segment(&bare, None, 0.004, None).expect("a plane");
        assert_eq!(s.instances.len(), 3);
    }

    #[test]
    fn two_touching_boxes_of_different_colours_are_two_instances() {
        // A green cube on the table and a red one resting on it.
        let c = scene(&[
            ([0.0, 0.0], 0.02, 0.004, [30, 160, 40]),
            ([0.0, 0.0], 0.015, 0.048, [200, 30, 30]),
        ]);
        let s = segment(&c, None, 0.004, None).expect("a plane");
        assert_eq!(
            s.instances.len(),
            2,
            "{:?}",
            s.instances.values().map(|c| c.len()).collect::<Vec<_>>()
        );
        let reds = |c: &PointCloud| {
            c.colors
                .as_ref()
                .map_or(0, |k| k.iter().filter(|x| x[0] > 150).count())
        };
        for c in s.instances.values() {
            let r = reds(c);
            assert!(
                r == 0 || r == c.len(),
                "an instance mixes the two colours: {r} of {}",
                c.len()
            );
        }
        assert!(s.plane.tilt_deg() < 0.5);
    }

    #[test]
    fn a_part_resting_on_one_of_its_colour_is_split_where_the_surfaces_crease() {
        // A white box standing on a wider white box (a mug on a plate of
        // its colour): the upper's sides rise from the lower's top.
        let c = scene(&[
            ([0.0, 0.0], 0.03, 0.004, [230, 230, 225]),
            ([0.0, 0.0], 0.015, 0.068, [230, 230, 225]),
        ]);
        let s = segment(&c, None, 0.004, None).expect("a plane");
        let mut sizes: Vec<usize> = s.instances.values().map(|c| c.len()).collect();
        sizes.sort();
        assert_eq!(sizes.len(), 2, "{sizes:?}");
        // Each instance is one box: the upper's points all above the
        // lower's top (z = 0.164), the lower's all at or below it.
        for c in s.instances.values() {
            let above = c.points.iter().filter(|p| p[2] > 0.166).count();
            assert!(
                above == 0 || above == c.len(),
                "{above} of {} above the lower's top",
                c.len()
            );
        }
        // One box alone: its top's convex edges split nothing.
        let one = scene(&[([0.0, 0.0], 0.03, 0.004, [230, 230, 225])]);
        assert_eq!(
            segment(&one, None, 0.004, None).expect("a plane").instances.len(),
            1
        );
    }

    #[test]
    fn a_floor_inside_a_parts_walls_is_that_parts_own() {
        // An open white box (four walls and a floor raised inside them, a
        // mug's body): its floor meets its walls, which rise above it, yet
        // also the walls' lower ring at its own height: one part.
        let s = 0.004;
        let mut pts = Vec::new();
        for i in 0..100 {
            for j in 0..100 {
                pts.push([-0.2 + i as f32 * s as f32, -0.2 + j as f32 * s as f32, 0.1]);
            }
        }
        let mut col = vec![[120u8, 120, 120]; pts.len()];
        let n = 16; // 6 cm across
        for i in 0..=n {
            for j in 0..=n {
                for k in 1..=20 {
                    let wall = i == 0 || j == 0 || i == n || j == n;
                    let floor = k == 3 && !wall;
                    if wall || floor {
                        pts.push([
                            (-0.032 + i as f64 * s) as f32,
                            (-0.032 + j as f64 * s) as f32,
                            (0.1 + k as f64 * s) as f32,
                        ]);
                        col.push([230, 230, 225]);
                    }
                }
            }
        }
        let mut c = PointCloud::from_points(pts);
        c.colors = Some(col);
        let seg = segment(&c, None, 0.004, None).expect("a plane");
        assert_eq!(
            seg.instances.len(),
            1,
            "{:?}",
            seg.instances.values().map(|c| c.len()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn a_part_of_two_colours_joined_at_its_side_is_one_instance() {
        // A grey box with a red box stuck to its side (a handle), both on
        // the table: one part; the same red box on top of it: two.
        let side = scene(&[
            ([0.0, 0.0], 0.02, 0.004, [90, 90, 85]),
            ([0.032, 0.0], 0.012, 0.012, [200, 30, 30]),
        ]);
        assert_eq!(
            segment(&side, None, 0.004, None)
                .expect("a plane")
                .instances
                .len(),
            1
        );
        let top = scene(&[
            ([0.0, 0.0], 0.02, 0.004, [90, 90, 85]),
            ([0.0, 0.0], 0.012, 0.048, [200, 30, 30]),
        ]);
        assert_eq!(
            segment(&top, None, 0.004, None).expect("a plane").instances.len(),
            2
        );
    }

    #[test]
    fn apart_parts_are_apart_and_the_gripper_is_not_a_part() {
        let c = scene(&[
            ([-0.1, 0.0], 0.02, 0.004, [200, 30, 30]),
            ([0.1, 0.05], 0.02, 0.004, [200, 30, 30]),
            ([0.0, -0.1], 0.015, 0.15, [80, 80, 85]),
        ]);
        // The gripper's model: a 3 cm cube about the TCP, which is at the
        // floating box's centre.
        let model = PointCloud::from_points(
            (0..8)
                .flat_map(|i| (0..8).flat_map(move |j| (0..8).map(move |k| [i, j, k])))
                .map(|[i, j, k]| {
                    [
                        (i as f32 - 3.5) * 0.004,
                        (j as f32 - 3.5) * 0.004,
                        (k as f32 - 3.5) * 0.004,
                    ]
                })
                .collect(),
        );
        let tcp = Pose::from_parts(
            nalgebra::Translation3::new(0.0, -0.1, 0.1 + 0.15 + 0.015),
            nalgebra::UnitQuaternion::identity(),
        );
        let without = segment(&c, None, 0.004, None).expect("a plane").instances.len();
        let s = segment(&c, Some(GripperAt { model: &model, tcp }), 0.004, None).expect("a plane");
        assert_eq!(without, 3);
        assert_eq!(s.instances.len(), 2);
        assert!(s.gripper.len() > 50);
    }

    #[test]
    fn a_camera_looking_down_at_a_plane_is_levelled_over_it() {
        // The table of `scene`, seen by a camera 0.8 m away looking down
        // 40° off the vertical: its points in the camera's frame.
        let table = scene(&[([0.0, 0.0], 0.03, 0.004, [200, 30, 30])]);
        let cam = Pose::from_parts(
            nalgebra::Translation3::new(0.0, -0.5, 0.75),
            nalgebra::UnitQuaternion::from_euler_angles(-std::f64::consts::PI + 0.7, 0.0, 0.0),
        );
        let local: Vec<Point3<f64>> = table
            .points
            .iter()
            .map(|p| cam.inverse_transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)))
            .collect();
        let level = levelling_pose(&local).expect("a plane");
        // Back in the levelled world the table is flat at z = 0 and the
        // camera above it at its true height over the table (0.65 m).
        let zs: Vec<f64> = local.iter().map(|p| (level * p).z).collect();
        let on = zs.iter().filter(|z| z.abs() < 0.002).count();
        assert!(on * 10 > zs.len() * 8, "{on} of {}", zs.len());
        assert!(
            (level.translation.vector.z - 0.65).abs() < 0.005,
            "{}",
            level.translation.vector.z
        );
    }

    #[test]
    fn no_plane_in_view_is_an_error() {
        // A wall: points on x = 0.
        let c = PointCloud::from_points(
            (0..50)
                .flat_map(|i| (0..50).map(move |j| [0.0, i as f32 * 0.004, j as f32 * 0.004]))
                .collect(),
        );
        assert!(matches!(
            segment(&c, None, 0.004, None),
            Err(SegmentError::NoPlane { .. })
        ));
    }

    #[test]
    fn an_unmoved_instance_keeps_its_id() {
        let a = scene(&[
            ([-0.1, 0.0], 0.02, 0.004, [200, 30, 30]),
            ([0.1, 0.0], 0.015, 0.004, [30, 30, 200]),
        ]);
        let first = segment(&a, None, 0.004, None).expect("a plane").instances;
        // The smaller one moved; the larger stayed.
        let b = scene(&[
            ([-0.1, 0.0], 0.02, 0.004, [200, 30, 30]),
            ([0.1, 0.1], 0.015, 0.004, [30, 30, 200]),
        ]);
        let second = carry_ids(&first, segment(&b, None, 0.004, None).expect("a plane").instances);
        let big_id = |m: &BTreeMap<u32, PointCloud>| *m.iter().max_by_key(|(_, c)| c.len()).expect("parts").0;
        assert_eq!(big_id(&first), big_id(&second));
        let small_id =
            |m: &BTreeMap<u32, PointCloud>| *m.iter().min_by_key(|(_, c)| c.len()).expect("parts").0;
        assert_ne!(small_id(&first), small_id(&second));
    }
}
