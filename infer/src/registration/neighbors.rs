//! Nearest-neighbour search in 3-D, the one spatial query every stage needs.
//!
//! A thin wrapper over kiddo's immutable k-d tree so that the rest of the
//! engine speaks `usize` indices and never has to care that an empty cloud
//! has no tree.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

pub struct KdTree {
    tree: Option<ImmutableKdTree<f32, 3>>,
}

impl KdTree {
    pub fn new(points: &[[f32; 3]]) -> Self {
        let tree = if points.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(points).ok()
        };
        Self { tree }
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
        let (Some(t), Some(n)) = (self.tree.as_ref(), NonZeroUsize::new(max_n)) else {
            return;
        };
        let res = t
            .query(q)
            .nearest_n::<SquaredEuclidean<f32>>(n)
            .within(radius * radius)
            .unsorted()
            .execute();
        out.extend(res.into_iter().map(|r| (r.item as usize, r.distance)));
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
