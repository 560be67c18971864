//! Closed-form rigid fit (Kabsch / Umeyama without scale) and the
//! deterministic random numbers RANSAC draws from.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The rigid transform minimising Σ‖T·src_i − dst_i‖². `None` for fewer
/// than three pairs or a degenerate (collinear) configuration.
pub fn kabsch(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Isometry3<f64>> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let cs = src.iter().sum::<Vector3<f64>>() / n as f64;
    let cd = dst.iter().sum::<Vector3<f64>>() / n as f64;
    let mut h = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        h += (s - cs) * (d - cd).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    if svd.singular_values[1] < 1e-12 * svd.singular_values[0].max(1e-300) {
        return None;
    }
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cd - rot * cs;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

/// SplitMix64: tiny, statistically sound for sampling, and cheap to seed
/// per hypothesis, which is what makes RANSAC independent of thread count.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A stream for item `index` of a run seeded with `seed`.
    pub fn for_item(seed: u64, index: u64) -> Self {
        let mut s = Self(seed ^ 0x9E37_79B9_7F4A_7C15u64.wrapping_mul(index.wrapping_add(1)));
        s.next_u64();
        s
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0), by Lemire's multiply-shift.
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kabsch_recovers_a_known_transform_and_rejects_collinear_points() {
        let t = Isometry3::new(Vector3::new(0.1, -0.3, 0.2), Vector3::new(0.4, -1.0, 2.0));
        let src = vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.1, 0.0, 0.0),
            Vector3::new(0.0, 0.2, 0.0),
            Vector3::new(0.0, 0.0, 0.3),
        ];
        let dst: Vec<_> = src
            .iter()
            .map(|p| t * nalgebra::Point3::from(*p))
            .map(|p| p.coords)
            .collect();
        let est = kabsch(&src, &dst).unwrap();
        assert!((est.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-12);
        let line = vec![Vector3::zeros(), Vector3::x(), Vector3::x() * 2.0];
        assert!(kabsch(&line, &line).is_none());
    }

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4).map(|_| SplitMix64::for_item(7, 3).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(
            SplitMix64::for_item(7, 3).next_u64(),
            SplitMix64::for_item(7, 4).next_u64()
        );
        let mut r = SplitMix64::for_item(1, 1);
        assert!((0..1000).all(|_| r.below(5) < 5));
    }
}
