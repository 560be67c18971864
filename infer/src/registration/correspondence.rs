//! Putative correspondences: nearest neighbours in FPFH space.
//!
//! A k-d tree is the textbook answer, but in 33 dimensions it degenerates to
//! visiting most leaves; a blocked brute force over the full distance matrix
//! gets both directions (source→target and target→source, for the mutual
//! filter) from one pass and vectorises well. `registration-bench --matcher`
//! measures the two side by side; brute force is the default because it won.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::fpfh::{FPFH_BINS, Feature};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Matcher {
    /// Blocked exhaustive search (default).
    BruteForce,
    /// kiddo k-d tree in 33-D, kept for comparison.
    KdTree,
}

#[derive(Clone, Debug, PartialEq)]
pub struct CorrespondenceConfig {
    /// Keep only pairs that are each other's nearest neighbour. Default on:
    /// it removes most outliers before RANSAC sees them.
    pub mutual: bool,
    /// Fall back to one-way matches when fewer mutual pairs survive.
    /// Default 30 (ten 3-point samples' worth).
    pub min_mutual: usize,
    pub matcher: Matcher,
}

impl Default for CorrespondenceConfig {
    fn default() -> Self {
        Self {
            mutual: true,
            min_mutual: 30,
            matcher: Matcher::BruteForce,
        }
    }
}

/// (source index, target index) pairs.
pub type Correspondences = Vec<(u32, u32)>;

/// Squared distance between two features. On x86_64 with explicit SSE2
/// (part of the x86_64 baseline, so always present): LLVM leaves the
/// 33-wide loop scalar, and this is the innermost loop of the matcher.
#[inline]
fn dist2(a: &Feature, b: &Feature) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            _mm_add_ps, _mm_loadu_ps, _mm_mul_ps, _mm_setzero_ps, _mm_storeu_ps, _mm_sub_ps,
        };
        // SAFETY: SSE2 is part of the x86_64 baseline; every load reads
        // four floats at offsets 0..32, inside the 33-float arrays.
        unsafe {
            let (pa, pb) = (a.as_ptr(), b.as_ptr());
            let mut acc0 = _mm_setzero_ps();
            let mut acc1 = _mm_setzero_ps();
            for k in (0..32).step_by(8) {
                let d0 = _mm_sub_ps(_mm_loadu_ps(pa.add(k)), _mm_loadu_ps(pb.add(k)));
                let d1 = _mm_sub_ps(_mm_loadu_ps(pa.add(k + 4)), _mm_loadu_ps(pb.add(k + 4)));
                acc0 = _mm_add_ps(acc0, _mm_mul_ps(d0, d0));
                acc1 = _mm_add_ps(acc1, _mm_mul_ps(d1, d1));
            }
            let mut lanes = [0.0f32; 4];
            _mm_storeu_ps(lanes.as_mut_ptr(), _mm_add_ps(acc0, acc1));
            let d = a[32] - b[32];
            (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + d * d
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let mut s = 0.0f32;
        for k in 0..FPFH_BINS {
            let d = a[k] - b[k];
            s += d * d;
        }
        s
    }
}

/// Nearest target for every source feature and nearest source for every
/// target feature. Ties go to the lower index, so the answer does not
/// depend on how the work was split.
fn nearest_both_ways(src: &[Feature], tgt: &[Feature], matcher: Matcher) -> (Vec<u32>, Vec<u32>) {
    match matcher {
        Matcher::BruteForce => brute_force(src, tgt),
        Matcher::KdTree => (kd_nearest(src, tgt), kd_nearest(tgt, src)),
    }
}

/// A block's row minima (target index per source row) and its partial
/// column minima (distance, source index).
type BlockResult = (Vec<u32>, Vec<(f32, u32)>);

/// Row minima of one block of source rows against every target, and the
/// block's partial column minima.
#[inline(never)]
fn block_minima(rows: &[Feature], base: u32, tgt: &[Feature]) -> BlockResult {
    let mut row_best = vec![(f32::INFINITY, 0u32); rows.len()];
    let mut col_best = vec![(f32::INFINITY, 0u32); tgt.len()];
    for (j, t) in tgt.iter().enumerate() {
        for (r, s) in rows.iter().enumerate() {
            let d = dist2(s, t);
            if d < row_best[r].0 {
                row_best[r] = (d, j as u32);
            }
            if d < col_best[j].0 {
                col_best[j] = (d, base + r as u32);
            }
        }
    }
    (row_best.into_iter().map(|x| x.1).collect(), col_best)
}

fn brute_force(src: &[Feature], tgt: &[Feature]) -> (Vec<u32>, Vec<u32>) {
    const BLOCK: usize = 64;
    // Each block of source rows yields its rows' minima and a partial column
    // minimum; partial minima are merged in block order.
    let blocks: Vec<BlockResult> = src
        .par_chunks(BLOCK)
        .enumerate()
        .map(|(b, rows)| block_minima(rows, (b * BLOCK) as u32, tgt))
        .collect();
    let mut s2t = Vec::with_capacity(src.len());
    let mut t2s = vec![(f32::INFINITY, 0u32); tgt.len()];
    for (rows, cols) in blocks {
        s2t.extend(rows);
        for (best, c) in t2s.iter_mut().zip(cols) {
            if c.0 < best.0 {
                *best = c;
            }
        }
    }
    (s2t, t2s.into_iter().map(|x| x.1).collect())
}

fn kd_nearest(queries: &[Feature], data: &[Feature]) -> Vec<u32> {
    let Ok(tree) = ImmutableKdTree::<f32, FPFH_BINS>::new_from_slice(data) else {
        return vec![0; queries.len()];
    };
    queries
        .par_iter()
        .map(|q| {
            tree.query(q)
                .nearest_one::<SquaredEuclidean<f32>>()
                .execute()
                .item
        })
        .collect()
}

/// Feature matches from source to target.
pub fn match_features(src: &[Feature], tgt: &[Feature], config: &CorrespondenceConfig) -> Correspondences {
    if src.is_empty() || tgt.is_empty() {
        return Vec::new();
    }
    let (s2t, t2s) = nearest_both_ways(src, tgt, config.matcher);
    if config.mutual {
        let mutual: Correspondences = s2t
            .iter()
            .enumerate()
            .filter(|&(i, &j)| t2s[j as usize] as usize == i)
            .map(|(i, &j)| (i as u32, j))
            .collect();
        if mutual.len() >= config.min_mutual {
            return mutual;
        }
    }
    s2t.iter().enumerate().map(|(i, &j)| (i as u32, j)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feats(n: usize, seed: u32) -> Vec<Feature> {
        let mut x = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                let mut f = [0.0; FPFH_BINS];
                for v in &mut f {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    *v = (x % 1000) as f32 / 10.0;
                }
                f
            })
            .collect()
    }

    #[test]
    fn distance_matches_the_definition() {
        let (a, b) = (feats(1, 5)[0], feats(1, 6)[0]);
        let plain: f32 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
        assert!((dist2(&a, &b) - plain).abs() <= 1e-3 * plain.max(1.0));
        assert_eq!(dist2(&a, &a), 0.0);
    }

    #[test]
    fn brute_force_and_kd_tree_agree_and_mutual_pairs_are_mutual() {
        let a = feats(300, 1);
        let mut b = feats(200, 2);
        // Plant exact matches: b[7] = a[42], b[150] = a[3].
        b[7] = a[42];
        b[150] = a[3];
        let (s2t, t2s) = brute_force(&a, &b);
        let (ks2t, kt2s) = (kd_nearest(&a, &b), kd_nearest(&b, &a));
        assert_eq!(s2t, ks2t);
        assert_eq!(t2s, kt2s);
        let cfg = CorrespondenceConfig {
            min_mutual: 1,
            ..Default::default()
        };
        let m = match_features(&a, &b, &cfg);
        assert!(m.contains(&(42, 7)) && m.contains(&(3, 150)));
        for &(i, j) in &m {
            assert_eq!(s2t[i as usize], j);
            assert_eq!(t2s[j as usize], i);
        }
        let cfg = CorrespondenceConfig {
            min_mutual: 10_000,
            ..Default::default()
        };
        assert_eq!(match_features(&a, &b, &cfg).len(), a.len());
    }
}
