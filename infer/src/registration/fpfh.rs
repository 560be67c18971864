//! Fast Point Feature Histograms (Rusu, Blodow, Beetz 2009).
//!
//! The 33-bin variant that Open3D's `ComputeFPFHFeature` computes, bin for
//! bin (three 11-bin histograms of the Darboux-frame angles, SPFH weighted
//! by inverse squared distance, each histogram scaled to sum to 100, plus the
//! point's own SPFH), so that features and parameters carry over between the
//! two tools and results can be compared like for like.

use rayon::prelude::*;

use super::neighbors::KdTree;

pub const FPFH_BINS: usize = 33;
pub type Feature = [f32; FPFH_BINS];

#[derive(Clone, Debug, PartialEq)]
pub struct FpfhConfig {
    /// Search radius, metres. Default 5·voxel, as in Open3D's examples and
    /// the Match Policy paper: large enough to see shape, not just a plane.
    pub radius: f64,
    /// Neighbour cap. Default 100.
    pub max_neighbors: usize,
}

impl FpfhConfig {
    pub fn for_voxel(voxel: f64) -> Self {
        Self {
            radius: 5.0 * voxel,
            max_neighbors: 100,
        }
    }
}

/// The pair features (alpha-like angle, phi, theta) of Open3D's
/// `ComputePairFeatures`; `None` where the frame is undefined.
#[inline]
fn pair_features(p1: [f64; 3], n1: [f64; 3], p2: [f64; 3], n2: [f64; 3]) -> Option<[f64; 3]> {
    let mut dp = [p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]];
    let d = (dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]).sqrt();
    if d == 0.0 {
        return None;
    }
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let angle1 = dot(n1, dp) / d;
    let angle2 = dot(n2, dp) / d;
    let (na, nb, f2);
    // Open3D compares acos(|angle|); acos is decreasing, so compare the
    // cosines the other way round and skip two acos per pair.
    if angle1.abs() < angle2.abs() {
        na = n2;
        nb = n1;
        dp = [-dp[0], -dp[1], -dp[2]];
        f2 = -angle2;
    } else {
        na = n1;
        nb = n2;
        f2 = angle1;
    }
    let v = cross(dp, na);
    let vn = dot(v, v).sqrt();
    if vn == 0.0 {
        return None;
    }
    let v = [v[0] / vn, v[1] / vn, v[2] / vn];
    let w = cross(na, v);
    let f1 = dot(v, nb);
    let f0 = atan2(dot(w, nb), dot(na, nb));
    Some([f0, f1, f2])
}

/// atan(u)'s Taylor coefficients, 1/(2k+1).
const ATAN_SERIES: [f64; 10] = {
    let mut c = [0.0; 10];
    let mut k = 0;
    while k < 10 {
        c[k] = 1.0 / (2 * k + 1) as f64;
        k += 1;
    }
    c
};

/// Past tan(π/8), atan is reduced by π/4 (see [`atan2`]).
const TAN_PI_8: f64 = 0.414_213_562_373_095;

/// `y.atan2(x)` to within 1e-9 rad, several times faster than libm's
/// (it ran once per neighbour pair and was a fifth of FPFH's time). A bin
/// can differ from Open3D's only for an angle within 1e-9 rad of a bin
/// edge. (0, 0) gives 0, as libm does.
#[inline]
fn atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = if ax < ay { (ax, ay) } else { (ay, ax) };
    if hi == 0.0 {
        return 0.0;
    }
    let t = lo / hi;
    // atan(t) = π/4 + atan(u) with |u| ≤ tan(π/8) ≈ 0.414 once t is past
    // tan(π/8); the Taylor series then converges to 1e-9 in ten terms.
    let (base, u) = if t > TAN_PI_8 {
        (FRAC_PI_4, (t - 1.0) / (t + 1.0))
    } else {
        (0.0, t)
    };
    let u2 = u * u;
    let mut p = ATAN_SERIES[9];
    for k in (0..9).rev() {
        p = ATAN_SERIES[k] - u2 * p;
    }
    let mut a = base + u * p;
    if ax < ay {
        a = FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = PI - a;
    }
    if y < 0.0 { -a } else { a }
}

#[inline]
fn bin(x: f64) -> usize {
    // Truncation is floor for x ≥ 0; NaN becomes 0, as before.
    (x.max(0.0) as usize).min(10)
}

fn widen(p: [f32; 3]) -> [f64; 3] {
    [p[0] as f64, p[1] as f64, p[2] as f64]
}

/// FPFH features of a cloud whose normals are known.
pub fn compute_fpfh(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    tree: &KdTree,
    config: &FpfhConfig,
) -> Vec<Feature> {
    let radius = config.radius as f32;
    let max_n = config.max_neighbors;
    // Neighbourhoods are needed twice (SPFH, then the weighted sum); keeping
    // them costs ~1 KB per point and halves the k-d tree work.
    let grid = tree.ball_grid(radius);
    let neigh: Vec<Vec<(usize, f32)>> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let mut nb = Vec::new();
            tree.neighbors_with(grid.as_ref(), &points[i], radius, max_n, &mut nb);
            nb
        })
        .collect();
    let spfh: Vec<[f64; FPFH_BINS]> = (0..points.len())
        .into_par_iter()
        .map(|i| spfh_of(i, points, normals, &neigh[i]))
        .collect();
    (0..points.len())
        .into_par_iter()
        .map(|i| fpfh_of(i, &spfh, &neigh[i]))
        .collect()
}

/// A pair's three bins (one per histogram); a degenerate pair counts in
/// bin 5/5/5, as Open3D counts it (its features are zero).
#[inline]
fn pair_bins(p: [f64; 3], n: [f64; 3], q: [f64; 3], m: [f64; 3]) -> [usize; 3] {
    match pair_features(p, n, q, m) {
        Some(f) => [
            bin(11.0 * (f[0] + std::f64::consts::PI) / (2.0 * std::f64::consts::PI)),
            bin(11.0 * (f[1] + 1.0) * 0.5),
            bin(11.0 * (f[2] + 1.0) * 0.5),
        ],
        None => [bin(11.0 * 0.5); 3],
    }
}

/// One point's SPFH. Where the CPU has AVX2, four neighbour pairs go
/// through one instruction stream ([`pair_bins4`]): the pair features'
/// branches are coin flips on real clouds, and their mispredictions cost
/// more than computing both sides in lanes.
#[inline(never)]
fn spfh_of(i: usize, points: &[[f32; 3]], normals: &[[f32; 3]], nb: &[(usize, f32)]) -> [f64; FPFH_BINS] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 was just detected.
        return unsafe { spfh_avx2(i, points, normals, nb) };
    }
    spfh_scalar(i, points, normals, nb)
}

/// [`spfh_of`] one pair at a time: the definition the vector form must
/// equal bit for bit.
fn spfh_scalar(i: usize, points: &[[f32; 3]], normals: &[[f32; 3]], nb: &[(usize, f32)]) -> [f64; FPFH_BINS] {
    let mut h = [0.0f64; FPFH_BINS];
    if nb.len() <= 1 {
        return h;
    }
    let incr = 100.0 / (nb.len() - 1) as f64;
    let (p, n) = (widen(points[i]), widen(normals[i]));
    for &(j, _) in nb.iter().filter(|n| n.0 != i) {
        count(&mut h, pair_bins(p, n, widen(points[j]), widen(normals[j])), incr);
    }
    h
}

/// One pair counted in each of the three histograms.
#[inline]
fn count(h: &mut [f64; FPFH_BINS], b: [usize; 3], incr: f64) {
    h[b[0]] += incr;
    h[11 + b[1]] += incr;
    h[22 + b[2]] += incr;
}

/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn spfh_avx2(
    i: usize,
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    nb: &[(usize, f32)],
) -> [f64; FPFH_BINS] {
    let mut h = [0.0f64; FPFH_BINS];
    if nb.len() <= 1 {
        return h;
    }
    let incr = 100.0 / (nb.len() - 1) as f64;
    let (p, n) = (widen(points[i]), widen(normals[i]));
    let mut others = nb.iter().map(|n| n.0).filter(|&j| j != i);
    let mut quad = [0usize; 4];
    loop {
        let mut k = 0;
        while k < 4 {
            let Some(j) = others.next() else { break };
            quad[k] = j;
            k += 1;
        }
        // Bins are added in neighbour order, as the scalar form adds them.
        if k < 4 {
            for &j in &quad[..k] {
                count(&mut h, pair_bins(p, n, widen(points[j]), widen(normals[j])), incr);
            }
            return h;
        }
        // SAFETY: AVX2 is enabled in this function.
        let b = unsafe { pair_bins4(p, n, quad, points, normals) };
        for l in 0..4 {
            count(&mut h, b.map(|lanes| lanes[l] as usize), incr);
        }
    }
}

/// [`pair_bins`] of `p` with four neighbours, one per lane: the scalar
/// form's operations in its order, each branch a blend, no fused
/// multiply-adds, so every lane's bins are the scalar form's.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn pair_bins4(
    p: [f64; 3],
    n: [f64; 3],
    quad: [usize; 4],
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
) -> [[i32; 4]; 3] {
    use std::arch::x86_64::*;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    let lanes = |c: &[[f32; 3]], k: usize| {
        _mm256_setr_pd(
            c[quad[0]][k] as f64,
            c[quad[1]][k] as f64,
            c[quad[2]][k] as f64,
            c[quad[3]][k] as f64,
        )
    };
    let (mul, add, sub, div) = (_mm256_mul_pd, _mm256_add_pd, _mm256_sub_pd, _mm256_div_pd);
    let sign = _mm256_set1_pd(-0.0);
    let zero = _mm256_setzero_pd();
    let neg = |x| _mm256_xor_pd(x, sign);
    let abs = |x| _mm256_andnot_pd(sign, x);
    // `if m { b } else { a }`
    let pick = |m, b, a| _mm256_blendv_pd(a, b, m);
    let dot = |a: [__m256d; 3], b: [__m256d; 3]| add(add(mul(a[0], b[0]), mul(a[1], b[1])), mul(a[2], b[2]));
    let cross = |a: [__m256d; 3], b: [__m256d; 3]| {
        [
            sub(mul(a[1], b[2]), mul(a[2], b[1])),
            sub(mul(a[2], b[0]), mul(a[0], b[2])),
            sub(mul(a[0], b[1]), mul(a[1], b[0])),
        ]
    };
    let n1 = n.map(|x| _mm256_set1_pd(x));
    let n2 = [lanes(normals, 0), lanes(normals, 1), lanes(normals, 2)];
    let q = [lanes(points, 0), lanes(points, 1), lanes(points, 2)];
    let dp = [0, 1, 2].map(|k| sub(q[k], _mm256_set1_pd(p[k])));
    let d = _mm256_sqrt_pd(dot(dp, dp));
    let angle1 = div(dot(n1, dp), d);
    let angle2 = div(dot(n2, dp), d);
    let swap = _mm256_cmp_pd::<_CMP_LT_OQ>(abs(angle1), abs(angle2));
    let na = [0, 1, 2].map(|k| pick(swap, n2[k], n1[k]));
    let nb = [0, 1, 2].map(|k| pick(swap, n1[k], n2[k]));
    let dp = dp.map(|x| pick(swap, neg(x), x));
    let f2 = pick(swap, neg(angle2), angle1);
    let v = cross(dp, na);
    let vn = _mm256_sqrt_pd(dot(v, v));
    let v = v.map(|x| div(x, vn));
    let w = cross(na, v);
    let f1 = dot(v, nb);

    // atan2(dot(w, nb), dot(na, nb)), as `atan2` computes it.
    let (y, x) = (dot(w, nb), dot(na, nb));
    let (ax, ay) = (abs(x), abs(y));
    let steep = _mm256_cmp_pd::<_CMP_LT_OQ>(ax, ay);
    let (lo, hi) = (pick(steep, ax, ay), pick(steep, ay, ax));
    let t = div(lo, hi);
    let one = _mm256_set1_pd(1.0);
    let far = _mm256_cmp_pd::<_CMP_GT_OQ>(t, _mm256_set1_pd(TAN_PI_8));
    let base = pick(far, _mm256_set1_pd(FRAC_PI_4), zero);
    let u = pick(far, div(sub(t, one), add(t, one)), t);
    let u2 = mul(u, u);
    let mut s = _mm256_set1_pd(ATAN_SERIES[9]);
    for k in (0..9).rev() {
        s = sub(_mm256_set1_pd(ATAN_SERIES[k]), mul(u2, s));
    }
    let mut a = add(base, mul(u, s));
    a = pick(steep, sub(_mm256_set1_pd(FRAC_PI_2), a), a);
    a = pick(
        _mm256_cmp_pd::<_CMP_LT_OQ>(x, zero),
        sub(_mm256_set1_pd(PI), a),
        a,
    );
    a = pick(_mm256_cmp_pd::<_CMP_LT_OQ>(y, zero), neg(a), a);
    let f0 = pick(_mm256_cmp_pd::<_CMP_EQ_OQ>(hi, zero), zero, a);

    let degenerate = _mm256_or_pd(
        _mm256_cmp_pd::<_CMP_EQ_OQ>(d, zero),
        _mm256_cmp_pd::<_CMP_EQ_OQ>(vn, zero),
    );
    let (eleven, half) = (_mm256_set1_pd(11.0), _mm256_set1_pd(0.5));
    // `bin`: max with 0 first (MAXPD returns its second operand, 0, for a
    // NaN, as f64::max does), then at most 10, then truncate.
    let bin = |x| {
        let x = pick(degenerate, _mm256_set1_pd(5.5), x);
        let x = _mm256_min_pd(_mm256_max_pd(x, zero), _mm256_set1_pd(10.0));
        let mut out = [0i32; 4];
        // SAFETY: `out` holds four i32.
        unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), _mm256_cvttpd_epi32(x)) };
        out
    };
    [
        bin(div(
            mul(eleven, add(f0, _mm256_set1_pd(PI))),
            _mm256_set1_pd(2.0 * PI),
        )),
        bin(mul(mul(eleven, add(f1, one)), half)),
        bin(mul(mul(eleven, add(f2, one)), half)),
    ]
}

#[inline(never)]
fn fpfh_of(i: usize, spfh: &[[f64; FPFH_BINS]], nb: &[(usize, f32)]) -> Feature {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 was just detected.
        return unsafe { fpfh_avx2(i, spfh, nb) };
    }
    fpfh_body(i, spfh, nb)
}

/// [`fpfh_body`] compiled for AVX2: four bins per instruction rather than
/// two. The same multiplies and adds in the same order (Rust never fuses
/// them), so the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn fpfh_avx2(i: usize, spfh: &[[f64; FPFH_BINS]], nb: &[(usize, f32)]) -> Feature {
    fpfh_body(i, spfh, nb)
}

#[inline(always)]
fn fpfh_body(i: usize, spfh: &[[f64; FPFH_BINS]], nb: &[(usize, f32)]) -> Feature {
    let mut out = [0.0f64; FPFH_BINS];
    if nb.len() <= 1 {
        return [0.0f32; FPFH_BINS];
    }
    for &(j, d2) in nb.iter().filter(|n| n.0 != i) {
        if d2 == 0.0 {
            continue;
        }
        let w = 1.0 / d2 as f64;
        for (o, h) in out.iter_mut().zip(&spfh[j]) {
            *o += h * w;
        }
    }
    // Each histogram's total, summed after the fact so that the loop
    // above has no cross-bin dependency and vectorises.
    let mut sum = [0.0f64; 3];
    for (k, o) in out.iter().enumerate() {
        sum[k / 11] += o;
    }
    for s in &mut sum {
        if *s != 0.0 {
            *s = 100.0 / *s;
        }
    }
    let mut f = [0.0f32; FPFH_BINS];
    for k in 0..FPFH_BINS {
        f[k] = (out[k] * sum[k / 11] + spfh[i][k]) as f32;
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX2 build of the weighted sum gives the baseline build's bits
    /// (a fused multiply-add would not).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_fpfh_is_the_baseline_one_bit_for_bit() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        use crate::registration::rigid::SplitMix64;
        let mut rng = SplitMix64::for_item(12, 0);
        let mut unit = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let spfh: Vec<[f64; FPFH_BINS]> = (0..64)
            .map(|_| std::array::from_fn(|_| (unit() * 1e3).floor() / 7.0))
            .collect();
        for i in 0..64 {
            let nb: Vec<(usize, f32)> = (0..64)
                .filter(|j| (i * 7 + j) % 3 != 0)
                .map(|j| (j, if j == 5 { 0.0 } else { (unit() * 1e-4) as f32 }))
                .collect();
            // SAFETY: AVX2 was just detected.
            let fast = unsafe { fpfh_avx2(i, &spfh, &nb) };
            let base = fpfh_body(i, &spfh, &nb);
            assert_eq!(fast.map(f32::to_bits), base.map(f32::to_bits), "point {i}");
        }
    }

    #[test]
    fn the_vector_spfh_is_the_scalar_one_bit_for_bit() {
        use crate::registration::rigid::SplitMix64;
        let mut rng = SplitMix64::for_item(11, 0);
        let mut unit = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0;
        let mut pts: Vec<[f32; 3]> = Vec::new();
        let mut nrm: Vec<[f32; 3]> = Vec::new();
        for _ in 0..600 {
            let p = [unit() * 0.02, unit() * 0.02, unit() * 0.005];
            let n = [unit(), unit(), unit() + 2.0];
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            pts.push(p.map(|x| x as f32));
            nrm.push(n.map(|x| (x / l) as f32));
        }
        // Degenerate pairs: a duplicate point (d = 0), axis-aligned normals
        // (ties between the angles), a neighbour along both points' common
        // normal (d > 0 but v = 0), and a normal that is not finite.
        pts.push(pts[0]);
        nrm.push(nrm[0]);
        for k in 0..8 {
            pts.push([0.001 * k as f32, 0.0, 0.0]);
            nrm.push([0.0, 0.0, 1.0]);
        }
        pts.push([0.0, 0.0, 0.002]);
        nrm.push([0.0, 0.0, 1.0]);
        pts.push([0.0, 0.001, 0.0]);
        nrm.push([f32::NAN, 0.0, 1.0]);
        // Isolated clusters of 2 to 6 points: 1 to 5 neighbours each, so
        // every remainder after whole groups of four (0 to 3) is seen.
        for size in 2..=6 {
            for k in 0..size {
                pts.push([1.0 + 0.1 * size as f32, 0.001 * k as f32, 0.0]);
                nrm.push([0.0, (0.1 * k as f32).sin(), (0.1 * k as f32).cos()]);
            }
        }
        let tree = KdTree::new(&pts);
        let mut nb = Vec::new();
        let mut pairs = 0;
        for i in 0..pts.len() {
            tree.neighbors(&pts[i], 0.02, 100, &mut nb);
            pairs += nb.len();
            let scalar = spfh_scalar(i, &pts, &nrm, &nb);
            let fast = spfh_of(i, &pts, &nrm, &nb);
            assert!(
                scalar.iter().zip(&fast).all(|(a, b)| a.to_bits() == b.to_bits()),
                "point {i}: {scalar:?} against {fast:?}"
            );
        }
        assert!(pairs > 30_000, "{pairs}");
    }

    #[test]
    fn fast_atan2_matches_libm() {
        let mut worst = 0.0f64;
        for i in 0..2000 {
            for j in 0..50 {
                let a = i as f64 * std::f64::consts::TAU / 2000.0 - std::f64::consts::PI;
                let r = 0.01 + j as f64 * 0.3;
                let (y, x) = (r * a.sin(), r * a.cos());
                worst = worst.max((atan2(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 1e-9, "{worst}");
        assert_eq!(atan2(0.0, 0.0), 0.0);
        assert_eq!(atan2(0.0, -1.0), std::f64::consts::PI);
        assert_eq!(atan2(1.0, 0.0), std::f64::consts::FRAC_PI_2);
    }

    #[test]
    fn each_histogram_sums_to_two_hundred_and_is_rigidly_invariant() {
        // A sphere cap: every point has neighbours, histograms are full.
        let mut pts = Vec::new();
        let mut nrm = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let (th, ph) = (i as f64 * 0.04, j as f64 * 0.157);
                let n = [th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()];
                pts.push([(0.05 * n[0]) as f32, (0.05 * n[1]) as f32, (0.05 * n[2]) as f32]);
                nrm.push([n[0] as f32, n[1] as f32, n[2] as f32]);
            }
        }
        let cfg = FpfhConfig::for_voxel(0.004);
        let f = compute_fpfh(&pts, &nrm, &KdTree::new(&pts), &cfg);
        // SPFH sums to 100 per histogram, the weighted part is scaled to 100.
        let s: f32 = f[100][..11].iter().sum();
        assert!((s - 200.0).abs() < 0.01, "{s}");
        // Rotate and translate: the features must not change.
        let rot = nalgebra::Rotation3::from_euler_angles(0.3, -0.7, 1.1);
        let moved: Vec<[f32; 3]> = pts
            .iter()
            .map(|p| {
                let q =
                    rot * nalgebra::Vector3::new(p[0], p[1], p[2]) + nalgebra::Vector3::new(0.3, 0.1, -0.2);
                [q.x, q.y, q.z]
            })
            .collect();
        let mn: Vec<[f32; 3]> = nrm
            .iter()
            .map(|n| {
                let q = rot * nalgebra::Vector3::new(n[0], n[1], n[2]);
                [q.x, q.y, q.z]
            })
            .collect();
        let g = compute_fpfh(&moved, &mn, &KdTree::new(&moved), &cfg);
        let diff: f32 = f[100].iter().zip(&g[100]).map(|(a, b)| (a - b).abs()).sum();
        assert!(diff < 1.0, "feature changed by {diff}");
    }
}
