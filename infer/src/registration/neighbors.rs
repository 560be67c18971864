//! Nearest-neighbour search in 3-D, the one spatial query every stage needs.
//!
//! kiddo's k-d tree answers neighbourhood queries (normals, FPFH, color
//! gradients); nearest-within-a-radius queries (ICP, fitness) go to a
//! [`FixedRadiusGrid`] per radius, built on first use. The rest of the
//! engine speaks `usize` indices and never has to care that an empty cloud
//! has no tree.

use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex};

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::fixed_radius::FixedRadiusGrid;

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
        out.clear();
        let (Some(t), Some(max_n)) = (self.tree.as_ref(), NonZeroUsize::new(max_n)) else {
            return;
        };
        // Everything within the radius, then the `max_n` nearest of those:
        // the same set as a bounded nearest-n query (ties to the lower
        // index), without its heap, which costs more than the selection on
        // surface clouds.
        t.query(q)
            .within::<SquaredEuclidean<f32>>(radius * radius)
            .unsorted()
            .visit(|r| out.push((r.item as usize, r.distance)));
        if out.len() > max_n.get() {
            out.select_nth_unstable_by(max_n.get() - 1, |a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            out.truncate(max_n.get());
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
}
