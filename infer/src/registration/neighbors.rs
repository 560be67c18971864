//! Nearest-neighbour search in 3-D, the one spatial query every stage needs.
//!
//! kiddo's k-d tree answers neighbourhood queries (normals, FPFH, color
//! gradients), or a [`BallGrid`] where every point of a cloud asks at one
//! radius; nearest-within-a-radius queries (ICP, fitness) go to a
//! [`FixedRadiusGrid`] per radius, built on first use. The rest of the
//! engine speaks `usize` indices and never has to care that an empty cloud
//! has no tree.

use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex};

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::fixed_radius::{FixedRadiusGrid, bounding_box};

pub struct KdTree {
    tree: Option<ImmutableKdTree<f32, 3>>,
    points: Vec<[f32; 3]>,
    /// Fixed-radius grids built so far, one per radius asked (a cloud is
    /// asked at one or two radii: its level's ICP and fitness distances);
    /// `None` where none could be built, so that it is not tried again.
    grids: Mutex<Vec<(f32, Option<Arc<FixedRadiusGrid>>)>>,
}

impl KdTree {
    pub fn new(points: &[[f32; 3]]) -> Self {
        let tree = if points.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(points).ok()
        };
        Self {
            tree,
            points: points.to_vec(),
            grids: Mutex::new(Vec::new()),
        }
    }

    /// Point `i` of the cloud the tree was built on.
    pub fn point(&self, i: usize) -> Option<[f32; 3]> {
        self.points.get(i).copied()
    }

    /// Nearest-within-`radius` queries, answered by a [`FixedRadiusGrid`]
    /// for that radius (built on first use, then shared), or by the tree
    /// when no grid can be built. Fetch once, query many times.
    pub fn within(&self, radius: f32) -> Within<'_> {
        if !(radius > 0.0 && radius.is_finite()) {
            return Within {
                tree: self,
                grid: None,
            };
        }
        let grid = {
            // A poisoned lock only means another registration panicked
            // mid-build; the grids already listed are complete.
            let mut grids = self.grids.lock().unwrap_or_else(|e| e.into_inner());
            match grids.iter().find(|(r, _)| *r == radius) {
                Some((_, g)) => g.clone(),
                None => {
                    let g = FixedRadiusGrid::new(&self.points, radius).map(Arc::new);
                    grids.push((radius, g.clone()));
                    g
                }
            }
        };
        Within { tree: self, grid }
    }

    /// Index and squared distance of the nearest point.
    #[inline]
    pub fn nearest(&self, q: &[f32; 3]) -> Option<(usize, f32)> {
        let t = self.tree.as_ref()?;
        let r = t.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
        Some((r.item as usize, r.distance))
    }

    /// The (at most) `max_n` nearest neighbours within `radius`, as (index,
    /// squared distance), in no particular order: every consumer sums over
    /// the set, and skipping the sort is a measurable share of FPFH's time.
    /// The query point itself is included when it belongs to the tree.
    pub fn neighbors(&self, q: &[f32; 3], radius: f32, max_n: usize, out: &mut Vec<(usize, f32)>) {
        self.neighbors_with(None, q, radius, max_n, out);
    }

    /// [`KdTree::neighbors`], from `grid` where it was built for this
    /// radius: the same set (the order differs).
    pub fn neighbors_with(
        &self,
        grid: Option<&BallGrid>,
        q: &[f32; 3],
        radius: f32,
        max_n: usize,
        out: &mut Vec<(usize, f32)>,
    ) {
        out.clear();
        let (Some(t), Some(max_n)) = (self.tree.as_ref(), NonZeroUsize::new(max_n)) else {
            return;
        };
        // Everything within the radius, then the `max_n` nearest of those:
        // the same set as a bounded nearest-n query (ties to the lower
        // index), without its heap, which costs more than the selection on
        // surface clouds.
        match grid.filter(|g| g.radius == radius) {
            Some(g) => g.within(q, out),
            None => t
                .query(q)
                .within::<SquaredEuclidean<f32>>(radius * radius)
                .unsorted()
                .visit(|r| out.push((r.item as usize, r.distance))),
        }
        if out.len() > max_n.get() {
            out.select_nth_unstable_by(max_n.get() - 1, |a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            out.truncate(max_n.get());
        }
    }

    /// A [`BallGrid`] of this tree's points at `radius`, for a pass that
    /// asks every point's neighbourhood (`None` where the cloud's box is too
    /// wide against the radius: the tree answers then).
    pub fn ball_grid(&self, radius: f32) -> Option<BallGrid> {
        BallGrid::new(&self.points, radius)
    }
}

/// Every point within one radius of a query, for passes that ask it of
/// every point of a cloud (normals, FPFH). Space is cut into cubes of side
/// a little over r, the points sorted by cube; a query reads the 3×3×3
/// cubes around its own, as nine contiguous runs. On surface clouds this
/// answers 1.5-3.6× faster than the k-d tree (a 4 cm box at 2 mm with
/// FPFH's 1 cm radius, a 20 cm box at 4 mm with the normals' 8 mm), and
/// the build costs a few queries' worth per point.
///
/// Distances are computed as kiddo computes them (`dx² + dy² + dz²` in
/// f32, in that order) and a point at exactly r counts, so the set is the
/// tree's, bit for bit.
pub struct BallGrid {
    radius: f32,
    r2: f32,
    origin: [f32; 3],
    inv_side: f32,
    dims: [usize; 3],
    /// Cell `c`'s points are entries `start[c]..start[c + 1]`.
    start: Vec<u32>,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    index: Vec<u32>,
}

/// Cells per point at most: a box wide against the radius would need more
/// cells than it has points (the tree answers there).
const BALL_CELLS_PER_POINT: usize = 4;

/// See [`BallGrid::new`]: cube coordinates stay below this.
const MAX_BALL_CUBES_PER_AXIS: f32 = 4000.0;

impl BallGrid {
    pub fn new(points: &[[f32; 3]], radius: f32) -> Option<Self> {
        if points.is_empty() || points.len() >= u32::MAX as usize || !(radius > 0.0 && radius.is_finite()) {
            return None;
        }
        let (lo, hi) = bounding_box(points);
        // A cube a thousandth wider than r: a point within r of the query
        // is then at most one cube away along each axis, as long as the
        // cube coordinates' rounding (about one f32 ulp each) stays under
        // half that thousandth, which holds below 4096 cubes per axis.
        let inv_side = 1.0 / (radius * 1.001);
        let mut dims = [0usize; 3];
        let mut cells = 1usize;
        for a in 0..3 {
            let span = (hi[a] - lo[a]) * inv_side;
            if !span.is_finite() || span >= MAX_BALL_CUBES_PER_AXIS {
                return None;
            }
            dims[a] = span as usize + 1;
            cells = cells.checked_mul(dims[a])?;
        }
        if cells > BALL_CELLS_PER_POINT * points.len() {
            return None;
        }
        let cell_of = |p: &[f32; 3]| {
            let c = [0, 1, 2].map(|a| (((p[a] - lo[a]) * inv_side) as usize).min(dims[a] - 1));
            (c[2] * dims[1] + c[1]) * dims[0] + c[0]
        };
        // Counting sort by cell; within a cell, points keep their order.
        let mut start = vec![0u32; cells + 1];
        for p in points {
            start[cell_of(p) + 1] += 1;
        }
        for c in 0..cells {
            start[c + 1] += start[c];
        }
        let mut next = start.clone();
        let n = points.len();
        let (mut x, mut y, mut z, mut index) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0u32; n]);
        for (i, p) in points.iter().enumerate() {
            let slot = &mut next[cell_of(p)];
            let k = *slot as usize;
            *slot += 1;
            (x[k], y[k], z[k], index[k]) = (p[0], p[1], p[2], i as u32);
        }
        Some(Self {
            radius,
            r2: radius * radius,
            origin: lo,
            inv_side,
            dims,
            start,
            x,
            y,
            z,
            index,
        })
    }

    /// Appends every point within the radius of `q` (index, squared
    /// distance) to `out`.
    fn within(&self, q: &[f32; 3], out: &mut Vec<(usize, f32)>) {
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for a in 0..3 {
            let c = ((q[a] - self.origin[a]) * self.inv_side).floor();
            // NaN, or more than a cube outside the box: nothing is near.
            if !(c >= -1.0 && c <= self.dims[a] as f32) {
                return;
            }
            let c = c as isize;
            lo[a] = (c - 1).max(0) as usize;
            hi[a] = (c + 1).min(self.dims[a] as isize - 1) as usize;
        }
        let [dx_, dy_, _] = self.dims;
        for cz in lo[2]..=hi[2] {
            for cy in lo[1]..=hi[1] {
                let row = (cz * dy_ + cy) * dx_;
                let run = self.start[row + lo[0]] as usize..self.start[row + hi[0] + 1] as usize;
                let (xs, ys, zs, ids) = (
                    &self.x[run.clone()],
                    &self.y[run.clone()],
                    &self.z[run.clone()],
                    &self.index[run],
                );
                // Every point is written and only a hit advances the end:
                // a third of a run's points are hits, in no pattern a
                // branch predictor could learn.
                let mut end = out.len();
                out.resize(end + xs.len(), (0, 0.0));
                let slots = &mut out[..];
                for k in 0..xs.len() {
                    let (dx, dy, dz) = (xs[k] - q[0], ys[k] - q[1], zs[k] - q[2]);
                    let d2 = dx * dx + dy * dy + dz * dz;
                    slots[end] = (ids[k] as usize, d2);
                    end += usize::from(d2 <= self.r2);
                }
                out.truncate(end);
            }
        }
    }
}

/// See [`KdTree::within`].
pub struct Within<'a> {
    tree: &'a KdTree,
    grid: Option<Arc<FixedRadiusGrid>>,
}

impl Within<'_> {
    /// The nearest point if one lies within the radius (index, squared
    /// distance); a point a few ulps beyond it may be returned, and without
    /// a grid the plain nearest point is: callers apply their own
    /// threshold.
    #[inline]
    pub fn nearest(&self, q: &[f32; 3]) -> Option<(usize, f32)> {
        match &self.grid {
            Some(g) => g.nearest(q),
            None => self.tree.nearest(q),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_nearest_and_radius_neighbours_sorted() {
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.3, 0.0]];
        let t = KdTree::new(&pts);
        assert_eq!(t.nearest(&[0.9, 0.0, 0.0]).map(|r| r.0), Some(1));
        let mut out = Vec::new();
        t.neighbors(&[0.0, 0.0, 0.0], 0.5, 10, &mut out);
        let mut got: Vec<usize> = out.iter().map(|r| r.0).collect();
        got.sort();
        assert_eq!(got, vec![0, 2, 3]);
        // Capped at the nearest two.
        t.neighbors(&[0.0, 0.0, 0.0], 0.5, 2, &mut out);
        let mut got: Vec<usize> = out.iter().map(|r| r.0).collect();
        got.sort();
        assert_eq!(got, vec![0, 2]);
        assert!(KdTree::new(&[]).nearest(&[0.0; 3]).is_none());
    }

    /// The ball grid's neighbourhoods are the tree's and a brute-force
    /// definition's, distances bit for bit: on a lattice with repeated
    /// points (ties at the cap go to the lower index) and points at
    /// exactly the radius (they count), from queries inside, on the edge
    /// of and outside the cloud.
    #[test]
    fn the_ball_grid_finds_what_the_tree_finds() {
        let mut pts = Vec::new();
        for i in 0..12 {
            for j in 0..12 {
                for k in 0..3 {
                    // Spacing 0.25: distances of 0.5 are exact in f32.
                    pts.push([i as f32 * 0.25, j as f32 * 0.25, k as f32 * 0.25]);
                }
            }
        }
        let copies = pts.clone();
        pts.extend(copies.iter().step_by(5));
        let tree = KdTree::new(&pts);
        let radius = 0.5f32;
        let grid = tree.ball_grid(radius).expect("a compact box");
        let brute = |q: &[f32; 3], max_n: usize| {
            let mut all: Vec<(usize, u32)> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                    (i, dx * dx + dy * dy + dz * dz)
                })
                .filter(|e| e.1 <= radius * radius)
                .map(|(i, d2)| (i, d2.to_bits()))
                .collect();
            all.sort_by(|a, b| {
                f32::from_bits(a.1)
                    .total_cmp(&f32::from_bits(b.1))
                    .then(a.0.cmp(&b.0))
            });
            all.truncate(max_n);
            all.sort();
            all
        };
        let sorted = |v: &[(usize, f32)]| {
            let mut v: Vec<(usize, u32)> = v.iter().map(|e| (e.0, e.1.to_bits())).collect();
            v.sort();
            v
        };
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let mut queries: Vec<[f32; 3]> = pts.iter().step_by(3).copied().collect();
        queries.extend([
            [-0.4, 1.0, 0.2],
            [3.2, 3.2, 0.7],
            [1.1, -0.6, 0.3],
            [10.0, 0.0, 0.0],
        ]);
        let mut boundary = 0;
        for q in &queries {
            for max_n in [4, 10, 1000] {
                tree.neighbors(q, radius, max_n, &mut a);
                tree.neighbors_with(Some(&grid), q, radius, max_n, &mut b);
                let want = brute(q, max_n);
                assert_eq!(sorted(&a), want, "tree at {q:?}, {max_n}");
                assert_eq!(sorted(&b), want, "grid at {q:?}, {max_n}");
                boundary += b.iter().filter(|e| e.1 == radius * radius).count();
            }
        }
        assert!(boundary > 0, "no neighbour at exactly the radius was tested");
        // No grid where none can help: an empty cloud, an unusable radius,
        // a box wide against the radius.
        assert!(KdTree::new(&[]).ball_grid(radius).is_none());
        assert!(tree.ball_grid(0.0).is_none() && tree.ball_grid(f32::NAN).is_none());
        assert!(
            KdTree::new(&[[0.0; 3], [100.0, 100.0, 100.0]])
                .ball_grid(0.01)
                .is_none()
        );
        // A line of points longer than the cubes' precision allows, though
        // it would need few cells.
        let line: Vec<[f32; 3]> = (0..20_000).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        assert!(KdTree::new(&line).ball_grid(0.04).is_none());
        assert!(KdTree::new(&line[..12_000]).ball_grid(0.04).is_some());
    }
}
