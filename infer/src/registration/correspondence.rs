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
        use std::arch::x86_64::_mm_storeu_ps;
        let mut lanes = [0.0f32; 4];
        // SAFETY: SSE2 is part of the x86_64 baseline; the store writes the
        // four floats of `lanes`.
        unsafe { _mm_storeu_ps(lanes.as_mut_ptr(), lane_sums(a, b)) };
        let d = a[32] - b[32];
        (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + d * d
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

/// The squared differences of bins 0..32, summed into four lanes (two
/// accumulators, added at the end): the part of [`dist2`] that the SSE
/// forms share, so that they all add the same products in the same order.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn lane_sums(a: &Feature, b: &Feature) -> std::arch::x86_64::__m128 {
    use std::arch::x86_64::{_mm_add_ps, _mm_loadu_ps, _mm_mul_ps, _mm_setzero_ps, _mm_sub_ps};
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    // SAFETY: SSE2 is part of the x86_64 baseline; every load reads four
    // floats at offsets 0..32, inside the 33-float arrays.
    unsafe {
        let mut acc0 = _mm_setzero_ps();
        let mut acc1 = _mm_setzero_ps();
        for k in (0..32).step_by(8) {
            let d0 = _mm_sub_ps(_mm_loadu_ps(pa.add(k)), _mm_loadu_ps(pb.add(k)));
            let d1 = _mm_sub_ps(_mm_loadu_ps(pa.add(k + 4)), _mm_loadu_ps(pb.add(k + 4)));
            acc0 = _mm_add_ps(acc0, _mm_mul_ps(d0, d0));
            acc1 = _mm_add_ps(acc1, _mm_mul_ps(d1, d1));
        }
        _mm_add_ps(acc0, acc1)
    }
}

/// [`dist2`] of four rows against one target, bit for bit the same sums:
/// the target stays in cache for all four, and the four horizontal sums
/// are done as one 4×4 transpose and two vector adds.
#[inline(always)]
fn dist2_x4(rows: [&Feature; 4], b: &Feature) -> [f32; 4] {
    #[cfg(target_arch = "x86_64")]
    {
        reduce_x4(rows.map(|a| lane_sums(a, b)), rows, b)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        rows.map(|a| dist2(a, b))
    }
}

/// [`dist2_x4`] with AVX: one 8-lane register holds exactly the two 4-lane
/// accumulators of the SSE form (same products, added in the same order),
/// so the distances are bit for bit the same on machines with and without
/// AVX, in half the instructions.
///
/// # Safety
/// The CPU must support AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn dist2_x4_avx(rows: [&Feature; 4], b: &Feature) -> [f32; 4] {
    use std::arch::x86_64::{
        _mm_add_ps, _mm256_add_ps, _mm256_castps256_ps128, _mm256_extractf128_ps, _mm256_loadu_ps,
        _mm256_mul_ps, _mm256_setzero_ps, _mm256_sub_ps,
    };
    let pb = b.as_ptr();
    let sums = rows.map(|a| {
        let pa = a.as_ptr();
        let mut acc = _mm256_setzero_ps();
        for k in (0..32).step_by(8) {
            // SAFETY: eight floats at offsets 0..32, inside the arrays.
            let d = unsafe { _mm256_sub_ps(_mm256_loadu_ps(pa.add(k)), _mm256_loadu_ps(pb.add(k))) };
            acc = _mm256_add_ps(acc, _mm256_mul_ps(d, d));
        }
        _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps(acc, 1))
    });
    reduce_x4(sums, rows, b)
}

/// Lane sums of four rows' accumulators, plus the 33rd bin: the same
/// `(l0 + l1) + (l2 + l3) + d²` as [`dist2`], four rows at a time.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn reduce_x4(sums: [std::arch::x86_64::__m128; 4], rows: [&Feature; 4], b: &Feature) -> [f32; 4] {
    use std::arch::x86_64::{_MM_TRANSPOSE4_PS, _mm_add_ps, _mm_set_ps, _mm_storeu_ps};
    let [mut l0, mut l1, mut l2, mut l3] = sums;
    let last = |a: &Feature| {
        let d = a[32] - b[32];
        d * d
    };
    let mut out = [0.0f32; 4];
    // SAFETY: SSE2 is part of the x86_64 baseline; the store writes the
    // four floats of `out`.
    unsafe {
        // Lane r of `lk` is now lane k of row r's sum.
        _MM_TRANSPOSE4_PS(&mut l0, &mut l1, &mut l2, &mut l3);
        let tail = _mm_set_ps(last(rows[3]), last(rows[2]), last(rows[1]), last(rows[0]));
        let total = _mm_add_ps(_mm_add_ps(_mm_add_ps(l0, l1), _mm_add_ps(l2, l3)), tail);
        _mm_storeu_ps(out.as_mut_ptr(), total);
    }
    out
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
fn block_minima(rows: &[Feature], base: u32, tgt: &[Feature]) -> BlockResult {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: AVX was just detected.
        return unsafe { block_minima_avx(rows, base, tgt) };
    }
    block_minima_with(rows, base, tgt, dist2_x4)
}

/// # Safety
/// The CPU must support AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn block_minima_avx(rows: &[Feature], base: u32, tgt: &[Feature]) -> BlockResult {
    // SAFETY: this function only runs where AVX is present.
    block_minima_with(rows, base, tgt, |r, b| unsafe { dist2_x4_avx(r, b) })
}

#[inline(always)]
fn block_minima_with(
    rows: &[Feature],
    base: u32,
    tgt: &[Feature],
    dist_x4: impl Fn([&Feature; 4], &Feature) -> [f32; 4],
) -> BlockResult {
    let mut row_best = vec![(f32::INFINITY, 0u32); rows.len()];
    let mut col_best = vec![(f32::INFINITY, 0u32); tgt.len()];
    let quads = rows.len() / 4 * 4;
    for (j, t) in tgt.iter().enumerate() {
        let mut visit = |r: usize, d: f32| {
            if d < row_best[r].0 {
                row_best[r] = (d, j as u32);
            }
            if d < col_best[j].0 {
                col_best[j] = (d, base + r as u32);
            }
        };
        for r in (0..quads).step_by(4) {
            let d = dist_x4([&rows[r], &rows[r + 1], &rows[r + 2], &rows[r + 3]], t);
            for (k, d) in d.into_iter().enumerate() {
                visit(r + k, d);
            }
        }
        for (r, s) in rows.iter().enumerate().skip(quads) {
            visit(r, dist2(s, t));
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
    fn four_row_kernels_give_dist2_bit_for_bit() {
        // The matcher's four-row forms (SSE, and AVX where the CPU has it)
        // must equal one-pair `dist2` exactly, or results would depend on
        // the block layout and on the machine.
        let rows = feats(4, 9);
        let quad = [&rows[0], &rows[1], &rows[2], &rows[3]];
        for t in feats(50, 10) {
            let one = quad.map(|r| dist2(r, &t).to_bits());
            assert_eq!(dist2_x4(quad, &t).map(f32::to_bits), one);
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx") {
                // SAFETY: AVX was just detected.
                let avx = unsafe { dist2_x4_avx(quad, &t) };
                assert_eq!(avx.map(f32::to_bits), one);
            }
        }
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
