//! RANSAC over feature correspondences: the global guess.
//!
//! Open3D's `RegistrationRANSACBasedOnFeatureMatching` with its two cheap
//! checkers (edge-length similarity, then per-sample distance) and its
//! adaptive stop, reorganised for speed and reproducibility:
//!
//! - hypotheses are drawn in fixed-size batches; hypothesis `i` draws from
//!   its own random stream `(seed, i)`, so the set of hypotheses, and the
//!   best one (ties go to the lower `i`), never depend on the thread count;
//! - a hypothesis is scored first on the correspondences (a few thousand
//!   distance tests), and only the best few of each batch pay for a full
//!   k-d tree validation over every source point.

use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;

use super::correspondence::Correspondences;
use super::evaluate::{Fit, evaluate_bounded};
use super::neighbors::KdTree;
use super::rigid::{SplitMix64, kabsch};
use super::v3;

#[derive(Clone, Debug, PartialEq)]
pub struct RansacConfig {
    /// Inlier distance, metres. Default 1.5·voxel (Open3D's examples, the
    /// paper's setting).
    pub max_correspondence_distance: f64,
    /// Edge-length similarity of the three sampled pairs. Default 0.9.
    pub edge_length_ratio: f64,
    /// Hard cap on hypotheses. Default 100 000.
    pub max_iterations: usize,
    /// Adaptive stop: stop once this probability of having drawn an
    /// all-inlier sample is reached. Default 0.999.
    pub confidence: f64,
    /// Hypotheses per parallel round. Default 512. Part of the result's
    /// definition (the stop is checked between rounds), so it is fixed
    /// rather than derived from the thread count.
    pub batch: usize,
    /// Full validations per round, best correspondence scores first.
    /// Default 8.
    pub validations_per_batch: usize,
}

impl RansacConfig {
    pub fn for_voxel(voxel: f64) -> Self {
        Self {
            max_correspondence_distance: 1.5 * voxel,
            edge_length_ratio: 0.9,
            max_iterations: 100_000,
            confidence: 0.999,
            batch: 512,
            validations_per_batch: 8,
        }
    }
}

#[derive(Clone, Debug)]
pub struct RansacResult {
    pub pose: Isometry3<f64>,
    pub fit: Fit,
    /// Hypotheses drawn.
    pub iterations: usize,
    /// Hypotheses that got a full validation.
    pub validations: usize,
}

struct Hypothesis {
    index: usize,
    pose: Isometry3<f64>,
    corr_inliers: usize,
}

/// The correspondences' points, gathered once per call into one array per
/// coordinate: every hypothesis counts its inliers over all of them, and
/// contiguous arrays let that count run as vector code, where indexing the
/// clouds through the pairs was a gather per point.
struct Pairs {
    s: [Vec<f32>; 3],
    t: [Vec<f32>; 3],
}

impl Pairs {
    fn new(src: &[[f32; 3]], tgt: &[[f32; 3]], corres: &Correspondences) -> Self {
        let axis = |cloud: &[[f32; 3]], a: usize, pick: fn(&(u32, u32)) -> u32| -> Vec<f32> {
            corres.iter().map(|c| cloud[pick(c) as usize][a]).collect()
        };
        Self {
            s: [0, 1, 2].map(|a| axis(src, a, |c| c.0)),
            t: [0, 1, 2].map(|a| axis(tgt, a, |c| c.1)),
        }
    }

    fn len(&self) -> usize {
        self.s[0].len()
    }

    fn source(&self, k: usize) -> Vector3<f64> {
        v3([self.s[0][k], self.s[1][k], self.s[2][k]])
    }

    fn target(&self, k: usize) -> Vector3<f64> {
        v3([self.t[0][k], self.t[1][k], self.t[2][k]])
    }

    /// Pairs that `m` (the transform's top three rows, in f32) brings
    /// within `max2` (squared). Where the CPU has AVX2 the same arithmetic
    /// runs eight pairs at a time (no fused operations, so the same count).
    fn inliers(&self, m: &[[f32; 4]; 3], max2: f32) -> usize {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 was just detected.
            return unsafe { self.inliers_avx2(m, max2) };
        }
        self.inliers_lanes(m, max2)
    }

    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn inliers_avx2(&self, m: &[[f32; 4]; 3], max2: f32) -> usize {
        self.inliers_lanes(m, max2)
    }

    #[inline(always)]
    fn inliers_lanes(&self, m: &[[f32; 4]; 3], max2: f32) -> usize {
        let [sx, sy, sz] = &self.s;
        let [tx, ty, tz] = &self.t;
        let n = self.len();
        let (sx, sy, sz, tx, ty, tz) = (&sx[..n], &sy[..n], &sz[..n], &tx[..n], &ty[..n], &tz[..n]);
        let mut count = 0usize;
        for k in 0..n {
            let p = [sx[k], sy[k], sz[k]];
            let x = m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + m[0][3] - tx[k];
            let y = m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + m[1][3] - ty[k];
            let z = m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3] - tz[k];
            count += usize::from(x * x + y * y + z * z <= max2);
        }
        count
    }
}

fn hypothesis(index: usize, seed: u64, pairs: &Pairs, cfg: &RansacConfig) -> Option<Hypothesis> {
    let mut rng = SplitMix64::for_item(seed, index as u64);
    let n = pairs.len();
    let a = rng.below(n);
    let mut b = rng.below(n);
    while b == a {
        b = rng.below(n);
    }
    let mut c = rng.below(n);
    while c == a || c == b {
        c = rng.below(n);
    }
    let s = [a, b, c].map(|k| pairs.source(k));
    let t = [a, b, c].map(|k| pairs.target(k));
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        let ds = (s[i] - s[j]).norm();
        let dt = (t[i] - t[j]).norm();
        if ds < dt * cfg.edge_length_ratio || dt < ds * cfg.edge_length_ratio {
            return None;
        }
    }
    let pose = kabsch(&s, &t)?;
    let max2 = cfg.max_correspondence_distance * cfg.max_correspondence_distance;
    for k in 0..3 {
        if ((pose * Point3::from(s[k])).coords - t[k]).norm_squared() > max2 {
            return None;
        }
    }
    // Correspondence score with the transform in f32: this is a filter, not
    // the reported number.
    let h = pose.to_homogeneous().cast::<f32>();
    let m = [0, 1, 2].map(|r| [h[(r, 0)], h[(r, 1)], h[(r, 2)], h[(r, 3)]]);
    Some(Hypothesis {
        index,
        pose,
        corr_inliers: pairs.inliers(&m, max2 as f32),
    })
}

/// Global registration of `src` onto `tgt` from feature correspondences.
/// `None` when there are fewer than three correspondences or no hypothesis
/// passes the checkers.
pub fn ransac(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    tgt_tree: &KdTree,
    corres: &Correspondences,
    cfg: &RansacConfig,
    seed: u64,
) -> Option<RansacResult> {
    if corres.len() < 3 {
        return None;
    }
    let pairs = Pairs::new(src, tgt, corres);
    let batch = cfg.batch.max(1);
    let mut best: Option<(Fit, Hypothesis)> = None;
    let mut best_corr = 0usize;
    let mut needed = cfg.max_iterations;
    let mut drawn = 0usize;
    let mut validations = 0usize;
    while drawn < needed.min(cfg.max_iterations) {
        let end = (drawn + batch).min(cfg.max_iterations);
        let mut hyps: Vec<Hypothesis> = (drawn..end)
            .into_par_iter()
            .filter_map(|i| hypothesis(i, seed, &pairs, cfg))
            .collect();
        drawn = end;
        hyps.sort_by(|a, b| b.corr_inliers.cmp(&a.corr_inliers).then(a.index.cmp(&b.index)));
        let round_best = hyps.first().map_or(0, |h| h.corr_inliers);
        let floor = (best_corr.max(round_best) as f64 * 0.7) as usize;
        hyps.retain(|h| h.corr_inliers >= floor.max(3));
        hyps.truncate(cfg.validations_per_batch.max(1));
        validations += hyps.len();
        // A hypothesis that cannot reach the best's inlier count cannot
        // win; the bound comes from earlier batches only, so the outcome
        // does not depend on the order within a batch.
        let must_reach = best.as_ref().map_or(0, |(f, _)| f.inliers);
        let fits: Vec<Option<Fit>> = hyps
            .par_iter()
            .map(|h| {
                evaluate_bounded(
                    src,
                    tgt_tree,
                    &h.pose,
                    cfg.max_correspondence_distance,
                    must_reach,
                )
            })
            .collect();
        for (fit, h) in fits.into_iter().zip(hyps) {
            let Some(fit) = fit else { continue };
            let wins = match &best {
                None => true,
                Some((bf, bh)) => fit.better_than(bf) || (fit == *bf && h.index < bh.index),
            };
            if wins {
                best_corr = best_corr.max(h.corr_inliers);
                best = Some((fit, h));
            }
        }
        best_corr = best_corr.max(round_best);
        if let Some((_, h)) = &best {
            let w = h.corr_inliers as f64 / corres.len() as f64;
            needed = needed_iterations(w, cfg.confidence, cfg.max_iterations);
        }
    }
    best.map(|(fit, h)| RansacResult {
        pose: h.pose,
        fit,
        iterations: drawn,
        validations,
    })
}

/// Iterations for `confidence` of one all-inlier 3-sample at inlier ratio `w`.
fn needed_iterations(w: f64, confidence: f64, cap: usize) -> usize {
    if w <= 0.0 {
        return cap;
    }
    if w >= 1.0 {
        return 1;
    }
    let k = (1.0 - confidence).ln() / (1.0 - w.powi(3)).ln();
    if k.is_finite() {
        (k.ceil() as usize).clamp(1, cap)
    } else {
        cap
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn stop_rule_matches_the_formula() {
        // w = 0.5: log(0.001)/log(1-0.125) = 51.7
        assert_eq!(needed_iterations(0.5, 0.999, 100_000), 52);
        assert_eq!(needed_iterations(0.0, 0.999, 1000), 1000);
        assert_eq!(needed_iterations(1e-9, 0.999, 1000), 1000);
    }

    #[test]
    fn finds_the_transform_among_outliers() {
        let mut rng = SplitMix64::for_item(3, 0);
        let mut u = || (rng.next_u64() % 10_000) as f32 / 10_000.0 * 0.2;
        let src: Vec<[f32; 3]> = (0..400).map(|_| [u(), u(), u()]).collect();
        let truth = Isometry3::new(Vector3::new(0.05, -0.02, 0.1), Vector3::new(0.2, 0.5, -0.3));
        let tgt: Vec<[f32; 3]> = src
            .iter()
            .map(|p| {
                let q = truth * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect();
        // 30 % right pairs, the rest shuffled.
        let corres: Correspondences = (0..400u32)
            .map(|i| {
                if i % 10 < 3 {
                    (i, i)
                } else {
                    (i, (i * 7919 + 13) % 400)
                }
            })
            .collect();
        let tree = KdTree::new(&tgt);
        let cfg = RansacConfig::for_voxel(0.004);
        let r = ransac(&src, &tgt, &tree, &corres, &cfg, 1).unwrap();
        assert!(r.fit.fitness > 0.99, "{:?}", r.fit);
        let d = r.pose.inverse() * truth;
        assert!(d.translation.vector.norm() < 1e-4 && d.rotation.angle() < 1e-3);
        assert!(r.iterations < 100_000);
    }
}
