//! Fitness and inlier RMSE, Open3D's definitions: the share of source
//! points with a target point within `max_distance`, and the RMS distance
//! of those inliers.
//!
//! Sums run over fixed-size chunks added in order, so the serial and the
//! parallel form give bit-identical numbers on any thread count.

use nalgebra::{Isometry3, Point3};
use rayon::prelude::*;

use super::neighbors::KdTree;

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Fit {
    pub fitness: f64,
    pub inlier_rmse: f64,
    pub inliers: usize,
}

impl Fit {
    /// Higher fitness wins; at equal fitness the lower RMSE.
    pub fn better_than(&self, other: &Fit) -> bool {
        self.fitness > other.fitness
            || (self.fitness == other.fitness && self.inlier_rmse < other.inlier_rmse)
    }
}

/// Points per work item: small enough that a 250-point coarse level still
/// splits across cores, fixed so that sums do not depend on thread count.
pub const CHUNK: usize = 256;

fn chunk_fit(points: &[[f32; 3]], tree: &KdTree, pose: &Isometry3<f64>, max2: f64) -> (usize, f64) {
    let (mut n, mut s) = (0, 0.0);
    let near = tree.within(max2.sqrt() as f32);
    for p in points {
        let q = pose * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        if let Some((_, d2)) = near.nearest(&[q.x as f32, q.y as f32, q.z as f32]) {
            let d2 = d2 as f64;
            if d2 <= max2 {
                n += 1;
                s += d2;
            }
        }
    }
    (n, s)
}

fn finish(parts: impl Iterator<Item = (usize, f64)>, total: usize) -> Fit {
    let (mut n, mut s) = (0usize, 0.0f64);
    for (a, b) in parts {
        n += a;
        s += b;
    }
    Fit {
        fitness: if total == 0 { 0.0 } else { n as f64 / total as f64 },
        inlier_rmse: if n == 0 { 0.0 } else { (s / n as f64).sqrt() },
        inliers: n,
    }
}

/// Fitness of `source` moved by `pose` against the target's tree.
pub fn evaluate(source: &[[f32; 3]], target: &KdTree, pose: &Isometry3<f64>, max_distance: f64) -> Fit {
    let max2 = max_distance * max_distance;
    let parts: Vec<_> = source
        .par_chunks(CHUNK)
        .map(|c| chunk_fit(c, target, pose, max2))
        .collect();
    finish(parts.into_iter(), source.len())
}

/// The same as [`evaluate`], on the calling thread (for use inside
/// parallel loops, where nesting would only add overhead).
/// [`evaluate_serial`] that gives up (`None`) as soon as the remaining
/// points cannot bring the inlier count up to `must_reach`: RANSAC
/// validates many hypotheses that lose to the best so far, and this one
/// cannot win or tie, so the answer is the same and most of its queries
/// are saved.
pub fn evaluate_bounded(
    source: &[[f32; 3]],
    target: &KdTree,
    pose: &Isometry3<f64>,
    max_distance: f64,
    must_reach: usize,
) -> Option<Fit> {
    let max2 = max_distance * max_distance;
    let (mut n, mut s) = (0usize, 0.0f64);
    for (k, c) in source.chunks(CHUNK).enumerate() {
        let (a, b) = chunk_fit(c, target, pose, max2);
        n += a;
        s += b;
        let left = source.len().saturating_sub((k + 1) * CHUNK);
        if n + left < must_reach {
            return None;
        }
    }
    Some(finish(std::iter::once((n, s)), source.len()))
}

pub fn evaluate_serial(
    source: &[[f32; 3]],
    target: &KdTree,
    pose: &Isometry3<f64>,
    max_distance: f64,
) -> Fit {
    let max2 = max_distance * max_distance;
    finish(
        source.chunks(CHUNK).map(|c| chunk_fit(c, target, pose, max2)),
        source.len(),
    )
}

/// Mean distance (metres) from each point of `points`, moved by `pose`, to
/// its nearest in `tree`, capped at `cap`; chunk sums added in order.
/// `grid`: answer through the tree's fixed-radius grid for `cap` (a cap of
/// a few voxels), else through the k-d tree itself (a cap of many voxels,
/// where a grid cell would list most of a small cloud), asking a grid of a
/// quarter of the cap first: a point found within it is the nearest, and
/// most points of a candidate worth scoring have one.
///
/// `hidden`: the tree's normals and a cap for points behind its surface
/// (see `Unseen`).
fn mean_capped(
    points: &[[f32; 3]],
    tree: &KdTree,
    pose: &Isometry3<f64>,
    cap: f64,
    grid: bool,
    hidden: Option<(&[[f32; 3]], Unseen)>,
) -> f64 {
    if points.is_empty() {
        return cap;
    }
    let near = tree.within(if grid { cap } else { 0.25 * cap } as f32);
    let parts: Vec<f64> = points
        .par_chunks(CHUNK)
        .map(|c| {
            c.iter()
                .map(|p| {
                    let q = pose * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                    let q = [q.x as f32, q.y as f32, q.z as f32];
                    let found = near.nearest(&q);
                    let found = if grid {
                        found
                    } else {
                        found.or_else(|| tree.nearest(&q))
                    };
                    let Some((j, d2)) = found else {
                        return cap;
                    };
                    let d = (d2 as f64).sqrt();
                    match hidden {
                        Some((normals, u)) if d > u.cap && u.behind(&q, tree.point(j), normals.get(j)) => {
                            u.cap
                        }
                        _ => d.min(cap),
                    }
                })
                .sum::<f64>()
        })
        .collect();
    parts.iter().sum::<f64>() / points.len() as f64
}

/// How far a point that lies behind the other cloud's surface counts.
///
/// Two views of one object rarely see the same sides. Where the observed
/// views missed a side that the demo's saw, the demo's points there lie
/// *behind* the observed surface (inside the object, seen from its
/// cameras), and under the right pose they are centimetres from any
/// observed point; a wrong pose that turns the seen sides onto each other
/// explains them better. A point *in front of* the other's surface is in
/// space that cloud's cameras saw empty, which only a wrong pose puts
/// there (a mug's handle turned into the air). So a point behind counts at
/// most `cap`, one in front its full distance.
///
/// Which side was seen comes from view hints (the direction toward the
/// camera that saw each point), which the ingest front end attaches to
/// the observed clouds; a demo library stores none, so the policy tests
/// only the demo's points against the observed surface. On policy-dev's
/// mug from one demo, the episode whose grasp went 12 cm off scored the
/// right yaw 0.24 mm worse than the wrong one; with this, 0.6 mm better.
/// Outward normals are no substitute: inside a hole they point into the
/// material, and the test then hid the hole's misfit (the peg's hole
/// block, turned 90°, won at 4.5 mm off).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Unseen {
    /// Metres a point behind the surface counts at most.
    pub cap: f64,
    /// Metres behind the surface (along the nearest point's normal) a
    /// point must lie to count as hidden: noise puts seen points on
    /// either side by a little.
    pub margin: f64,
}

impl Unseen {
    fn behind(&self, q: &[f32; 3], p: Option<[f32; 3]>, n: Option<&[f32; 3]>) -> bool {
        let (Some(p), Some(n)) = (p, n) else {
            return false;
        };
        let along: f32 = (0..3).map(|a| (q[a] - p[a]) * n[a]).sum();
        (along as f64) < -self.margin
    }
}

/// Each cloud's normals turned toward the cameras that saw it, where it
/// carries view hints, and how far a hidden point counts (see `Unseen`).
/// A cloud without hints hides nothing: outward normals turn into the
/// material inside a hole.
#[derive(Clone, Copy)]
pub struct Sides<'a> {
    pub source: Option<&'a [[f32; 3]]>,
    pub target: Option<&'a [[f32; 3]]>,
    pub unseen: Unseen,
}

/// Two-way truncated Chamfer distance of a pose, metres: the mean of (each
/// moved source point's distance to the target, capped at `cap`) and (each
/// target point's distance to the moved source, capped at `target_cap`).
/// The forward cap is wide, so that a part in the air costs what it is off;
/// the backward one narrow, since a one-sided view leaves much of the
/// target unexplained under any pose, and that must not dominate.
///
/// This is the score that tells candidates apart. Fitness at 1.5 voxels
/// asks only whether the source lands on *some* surface, and a one-sided
/// view of a small cube, a bar lying instead of standing or a mug turned
/// so its handle is in the air all land on some surface: 0.95-1.0 for
/// right and wrong alike. The reverse direction asks whether the target is
/// explained, which the handle, the bar's length and the cube's far faces
/// decide; the continuous distance sees sub-voxel differences that a
/// count at a threshold does not.
///
/// `sides`, where given: each direction's points that lie behind the
/// other cloud's seen surface count at most `Unseen::cap`.
#[allow(clippy::too_many_arguments)]
pub fn truncated_chamfer(
    source: &[[f32; 3]],
    source_tree: &KdTree,
    target: &[[f32; 3]],
    target_tree: &KdTree,
    pose: &Isometry3<f64>,
    cap: f64,
    target_cap: f64,
    sides: Option<Sides<'_>>,
) -> f64 {
    let forward = mean_capped(
        source,
        target_tree,
        pose,
        cap,
        false,
        sides.and_then(|s| s.target.zip(Some(s.unseen))),
    );
    let backward = mean_capped(
        target,
        source_tree,
        &pose.inverse(),
        target_cap,
        true,
        sides.and_then(|s| s.source.zip(Some(s.unseen))),
    );
    0.5 * (forward + backward)
}

/// Mean intensity difference over the geometric inliers (moved source
/// points with a target point within `max_distance`), or `None` without
/// colors or inliers. The caller passes intensities with the shading
/// taken out (`Level::albedo`), so a change of light does not count.
pub fn color_disagreement(
    source: &[[f32; 3]],
    source_intensity: Option<&[f32]>,
    target: &KdTree,
    target_intensity: Option<&[f32]>,
    pose: &Isometry3<f64>,
    max_distance: f64,
) -> Option<f64> {
    let (si, ti) = (source_intensity?, target_intensity?);
    let near = target.within(max_distance as f32);
    let max2 = max_distance * max_distance;
    let parts: Vec<(usize, f64)> = source
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(k, c)| {
            let (mut n, mut s) = (0usize, 0.0f64);
            for (i, p) in c.iter().enumerate() {
                let q = pose * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                if let Some((j, d2)) = near.nearest(&[q.x as f32, q.y as f32, q.z as f32])
                    && (d2 as f64) <= max2
                {
                    n += 1;
                    s += (si[k * CHUNK + i] - ti[j]).abs() as f64;
                }
            }
            (n, s)
        })
        .collect();
    let (n, s) = parts.iter().fold((0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    (n > 0).then(|| s / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::rigid::SplitMix64;

    /// The wide cap's narrow grid in front of the k-d tree gives what the
    /// tree alone gave, bit for bit, for poses that put the points on the
    /// surface, beside it and far off it.
    #[test]
    fn the_wide_cap_answers_as_the_tree_does() {
        let mut rng = SplitMix64::for_item(3, 0);
        let mut uniform = move || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        let target: Vec<[f32; 3]> = (0..2000)
            .map(|_| {
                let (u, v) = (uniform() * 0.1, uniform() * 0.1);
                [u, v, 0.02 * (30.0 * u).sin()]
            })
            .collect();
        let source: Vec<[f32; 3]> = target.iter().step_by(3).copied().collect();
        let tree = KdTree::new(&target);
        let cap = 0.04;
        let mut hits_and_misses = [0usize; 2];
        for shift in [0.0, 0.003, 0.012, 0.03, 0.2] {
            let pose = Isometry3::translation(shift, -0.5 * shift, shift);
            let by_tree: f64 = source
                .chunks(CHUNK)
                .map(|c| {
                    c.iter()
                        .map(|p| {
                            let q = pose * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                            let (_, d2) = tree.nearest(&[q.x as f32, q.y as f32, q.z as f32]).expect("tree");
                            hits_and_misses[usize::from((d2 as f64).sqrt() > 0.25 * cap)] += 1;
                            (d2 as f64).sqrt().min(cap)
                        })
                        .sum::<f64>()
                })
                .collect::<Vec<f64>>()
                .iter()
                .sum::<f64>()
                / source.len() as f64;
            let got = mean_capped(&source, &tree, &pose, cap, false, None);
            assert_eq!(
                got.to_bits(),
                by_tree.to_bits(),
                "shift {shift}: {got} against {by_tree}"
            );
        }
        assert!(hits_and_misses.iter().all(|&n| n > 500), "{hits_and_misses:?}");
    }
}
