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

/// Squared distance between two features, as the matcher computes it:
/// `|a|² + |b|² − 2 a·b`, each sum a chain of fused multiply-adds over the
/// bins in order. The dot-product form turns the distance matrix into a
/// matrix product (one FMA per bin and pair, where the difference form
/// takes three operations), and fused operations round the same with or
/// without hardware FMA, so every machine and every split of the work
/// gets the same bits. FPFH bins sum to 100 per histogram, so the
/// cancellation costs about 1e-3 of a squared distance of order 10²-10⁴:
/// only exact near-ties can turn.
#[cfg(test)]
fn dist2(a: &Feature, b: &Feature) -> f32 {
    combine(norm2(a), norm2(b), dot(a, b))
}

fn dot(a: &Feature, b: &Feature) -> f32 {
    a.iter().zip(b).fold(0.0, |s, (x, y)| x.mul_add(*y, s))
}

fn norm2(a: &Feature) -> f32 {
    dot(a, a)
}

#[inline(always)]
fn combine(na: f32, nb: f32, dot: f32) -> f32 {
    (na + nb) - (dot + dot)
}

/// Targets per block: one AVX register's lanes.
const LANES: usize = 8;

/// The target features bin-major in blocks of [`LANES`], so that one load
/// gives one bin of eight targets; a missing target's norm is infinite,
/// which no distance beats.
struct Blocks {
    bins: Vec<[[f32; LANES]; FPFH_BINS]>,
    norms: Vec<[f32; LANES]>,
    len: usize,
}

impl Blocks {
    fn new(f: &[Feature]) -> Self {
        // An even number of blocks: the vector matcher takes them in pairs.
        let n = f.len().div_ceil(2 * LANES) * 2;
        let mut bins = vec![[[0.0; LANES]; FPFH_BINS]; n];
        let mut norms = vec![[f32::INFINITY; LANES]; n];
        for (j, x) in f.iter().enumerate() {
            let (b, l) = (j / LANES, j % LANES);
            for k in 0..FPFH_BINS {
                bins[b][k][l] = x[k];
            }
            norms[b][l] = norm2(x);
        }
        Self {
            bins,
            norms,
            len: f.len(),
        }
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
fn block_minima(rows: &[Feature], na: &[f32], base: u32, tgt: &Blocks) -> BlockResult {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: AVX2 and FMA were just detected.
        return unsafe { block_minima_avx2(rows, na, base, tgt) };
    }
    block_minima_scalar(rows, na, base, tgt)
}

/// [`block_minima`] one pair at a time: the definition the vector form
/// must equal bit for bit.
fn block_minima_scalar(rows: &[Feature], na: &[f32], base: u32, tgt: &Blocks) -> BlockResult {
    let mut row_best = vec![(f32::INFINITY, 0u32); rows.len()];
    let mut col_best = vec![(f32::INFINITY, 0u32); tgt.len];
    for (j, col) in col_best.iter_mut().enumerate() {
        let (b, l) = (j / LANES, j % LANES);
        for (r, (row, best)) in rows.iter().zip(&mut row_best).enumerate() {
            let dot = (0..FPFH_BINS).fold(0.0f32, |s, k| row[k].mul_add(tgt.bins[b][k][l], s));
            let d = combine(na[r], tgt.norms[b][l], dot);
            if d < best.0 {
                *best = (d, j as u32);
            }
            if d < col.0 {
                *col = (d, base + r as u32);
            }
        }
    }
    (row_best.into_iter().map(|x| x.1).collect(), col_best)
}

/// [`block_minima_scalar`] with AVX2 and FMA: four source rows against
/// sixteen targets (two blocks) per step, one broadcast bin of each row
/// times one bin of eight targets. Eight accumulators hide the FMA
/// latency (four would leave the units idle half the time). Each lane
/// runs the scalar form's chain of fused multiply-adds in the same order,
/// so the distances are the same bits; minima keep the first of equals per
/// lane, and lanes are merged by (distance, index), which is the scalar
/// form's first of equals.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_minima_avx2(rows: &[Feature], na: &[f32], base: u32, tgt: &Blocks) -> BlockResult {
    use std::arch::x86_64::*;
    let inf = _mm256_set1_ps(f32::INFINITY);
    let zero = _mm256_setzero_ps();
    // Per row: the best distance and target index in each lane.
    let mut row_best = vec![(inf, zero); rows.len()];
    let mut col_best = vec![(f32::INFINITY, 0u32); tgt.len];
    let lane_offsets = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let quads = rows.len() / 4 * 4;
    for (pair, (bins, norms)) in tgt
        .bins
        .chunks_exact(2)
        .zip(tgt.norms.chunks_exact(2))
        .enumerate()
    {
        let first = pair * 2 * LANES;
        // SAFETY (every load here): eight floats of one `[f32; 8]`.
        let nb = unsafe {
            [
                _mm256_loadu_ps(norms[0].as_ptr()),
                _mm256_loadu_ps(norms[1].as_ptr()),
            ]
        };
        let jv = [0, 1].map(|h| {
            _mm256_castsi256_ps(_mm256_add_epi32(
                _mm256_set1_epi32((first + h * LANES) as i32),
                lane_offsets,
            ))
        });
        let mut cols = [(inf, zero); 2];
        let mut visit = |r: usize, best: &mut (__m256, __m256), dot: [__m256; 2]| {
            let iv = _mm256_castsi256_ps(_mm256_set1_epi32((base + r as u32) as i32));
            let nr = _mm256_set1_ps(na[r]);
            for h in 0..2 {
                let d = _mm256_sub_ps(_mm256_add_ps(nr, nb[h]), _mm256_add_ps(dot[h], dot[h]));
                let m = _mm256_cmp_ps::<_CMP_LT_OQ>(d, best.0);
                *best = (_mm256_blendv_ps(best.0, d, m), _mm256_blendv_ps(best.1, jv[h], m));
                let m = _mm256_cmp_ps::<_CMP_LT_OQ>(d, cols[h].0);
                cols[h] = (
                    _mm256_blendv_ps(cols[h].0, d, m),
                    _mm256_blendv_ps(cols[h].1, iv, m),
                );
            }
        };
        for (q, (p, best)) in rows.chunks_exact(4).zip(row_best.chunks_exact_mut(4)).enumerate() {
            let mut acc = [[zero; 2]; 4];
            for k in 0..FPFH_BINS {
                let t = unsafe {
                    [
                        _mm256_loadu_ps(bins[0][k].as_ptr()),
                        _mm256_loadu_ps(bins[1][k].as_ptr()),
                    ]
                };
                for (a, row) in acc.iter_mut().zip(p) {
                    let x = _mm256_set1_ps(row[k]);
                    a[0] = _mm256_fmadd_ps(x, t[0], a[0]);
                    a[1] = _mm256_fmadd_ps(x, t[1], a[1]);
                }
            }
            for (i, (dot, best)) in acc.into_iter().zip(best).enumerate() {
                visit(q * 4 + i, best, dot);
            }
        }
        for (r, (row, best)) in rows.iter().zip(&mut row_best).enumerate().skip(quads) {
            let mut acc = [zero; 2];
            for k in 0..FPFH_BINS {
                let x = _mm256_set1_ps(row[k]);
                let t = unsafe {
                    [
                        _mm256_loadu_ps(bins[0][k].as_ptr()),
                        _mm256_loadu_ps(bins[1][k].as_ptr()),
                    ]
                };
                acc = [_mm256_fmadd_ps(x, t[0], acc[0]), _mm256_fmadd_ps(x, t[1], acc[1])];
            }
            visit(r, best, acc);
        }
        for (h, (cd, ci)) in cols.into_iter().enumerate() {
            let (d, i) = lanes(cd, ci);
            let at = first + h * LANES;
            for (l, col) in col_best.iter_mut().skip(at).take(LANES).enumerate() {
                *col = (d[l], i[l]);
            }
        }
    }
    let rows_best = row_best
        .into_iter()
        .map(|(d, i)| {
            let (d, i) = lanes(d, i);
            let mut best = (f32::INFINITY, 0u32);
            for (d, i) in d.into_iter().zip(i) {
                if d < best.0 || (d == best.0 && i < best.1) {
                    best = (d, i);
                }
            }
            best.1
        })
        .collect();
    (rows_best, col_best)
}

/// The eight lanes of a distance vector and its index vector.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn lanes(d: std::arch::x86_64::__m256, i: std::arch::x86_64::__m256) -> ([f32; LANES], [u32; LANES]) {
    use std::arch::x86_64::_mm256_storeu_ps;
    let (mut d8, mut i8) = ([0.0f32; LANES], [0u32; LANES]);
    // SAFETY: each store writes the eight lanes of an 8-element array.
    unsafe {
        _mm256_storeu_ps(d8.as_mut_ptr(), d);
        _mm256_storeu_ps(i8.as_mut_ptr().cast(), i);
    }
    (d8, i8)
}

fn brute_force(src: &[Feature], tgt: &[Feature]) -> (Vec<u32>, Vec<u32>) {
    const BLOCK: usize = 64;
    let blocks = Blocks::new(tgt);
    let na: Vec<f32> = src.iter().map(norm2).collect();
    // Each block of source rows yields its rows' minima and a partial column
    // minimum; partial minima are merged in block order.
    let results: Vec<BlockResult> = src
        .par_chunks(BLOCK)
        .zip(na.par_chunks(BLOCK))
        .enumerate()
        .map(|(b, (rows, na))| block_minima(rows, na, (b * BLOCK) as u32, &blocks))
        .collect();
    let mut s2t = Vec::with_capacity(src.len());
    let mut t2s = vec![(f32::INFINITY, 0u32); tgt.len()];
    for (rows, cols) in results {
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
        assert!(dist2(&a, &a).abs() <= 1e-6 * norm2(&a));
    }

    #[test]
    fn the_vector_matcher_gives_the_scalar_answer_bit_for_bit() {
        // Row counts and target counts off the 4-row and 8-lane grid, and
        // planted duplicates (exact ties) to exercise the first-of-equals
        // rule: the vector form must equal the scalar one exactly, or the
        // matches would depend on the machine.
        let mut rows = feats(67, 9);
        let mut tgt = feats(29, 10);
        tgt[20] = tgt[3];
        rows[50] = rows[6];
        tgt[11] = rows[6];
        let blocks = Blocks::new(&tgt);
        let na: Vec<f32> = rows.iter().map(norm2).collect();
        let scalar = block_minima_scalar(&rows, &na, 100, &blocks);
        assert_eq!(scalar.0[6], 11);
        assert_eq!(scalar.1[11].1, 106, "the first of two equal rows");
        let bits = |r: &BlockResult| {
            (
                r.0.clone(),
                r.1.iter().map(|c| (c.0.to_bits(), c.1)).collect::<Vec<_>>(),
            )
        };
        let vector = block_minima(&rows, &na, 100, &blocks);
        assert_eq!(bits(&vector), bits(&scalar));
        // And the scalar form is the definition: nearest by `dist2`,
        // first of equals.
        for (r, row) in rows.iter().enumerate() {
            let d: Vec<f32> = tgt.iter().map(|t| dist2(row, t)).collect();
            let first = (0..d.len()).min_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap();
            assert_eq!(scalar.0[r] as usize, first);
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
