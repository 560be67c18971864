//! Rigid poses.
//!
//! `f64` because poses are composed many times (`a_place * a_pick`, TF
//! chains) and errors are reported in tenths of a millimetre.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};

/// A rigid transform, mapping points of a child frame into its parent.
pub type Pose = Isometry3<f64>;

/// The pose as a row-major 4×4 matrix, the layout of files and tables.
pub fn to_row_major(pose: &Pose) -> [f64; 16] {
    let m = pose.to_homogeneous();
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)];
        }
    }
    out
}

/// The pose of a row-major 4×4 matrix. The rotation block is projected to
/// the nearest rotation, since matrices written as text by other tools are
/// orthonormal only to their printed precision.
pub fn from_row_major(m: &[f64; 16]) -> Pose {
    let mat = Matrix4::from_row_slice(m);
    from_matrix(&mat)
}

/// The pose of a homogeneous matrix (rotation block re-orthonormalised).
pub fn from_matrix(m: &Matrix4<f64>) -> Pose {
    let mut r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    // The nearest rotation of s·R is R's: scaled to unit size first, since
    // nalgebra's projection loops for ever on entries of 1e300 (fuzzing
    // found a Parquet file with one). A block that is not finite has no
    // nearest rotation; readers refuse it first (`is_rigid`).
    let scale = r.amax();
    let rot = if scale.is_finite() && scale > 0.0 {
        r /= scale;
        Rotation3::from_matrix_eps(&r, 1e-12, 100, Rotation3::identity())
    } else {
        Rotation3::identity()
    };
    Pose::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// Whether a row-major 4×4 matrix is a rigid pose: finite, bottom row
/// `0 0 0 1`, rotation block orthonormal (to 1e-3, what text written at
/// six digits keeps) with determinant +1. What readers check before
/// [`from_row_major`], so a damaged file is an error, not a made-up pose.
pub fn is_rigid(m: &[f64; 16]) -> bool {
    if !m.iter().all(|x| x.is_finite()) {
        return false;
    }
    let bottom = (m[12].abs() + m[13].abs() + m[14].abs() + (m[15] - 1.0).abs()) < 1e-6;
    let r = Matrix3::from_row_slice(&[m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]]);
    let off = (r.transpose() * r - Matrix3::identity()).amax();
    bottom && off < 1e-3 && r.determinant() > 0.0
}

/// Translation error (metres) and rotation error (degrees) between poses.
pub fn pose_error(a: &Pose, b: &Pose) -> (f64, f64) {
    let d = a.inverse() * b;
    (
        (a.translation.vector - b.translation.vector).norm(),
        d.rotation.angle().to_degrees(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn row_major_round_trip() {
        let p = Pose::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.3, 0.2, -1.1));
        let m = to_row_major(&p);
        assert!((m[3] - 0.1).abs() < 1e-15 && (m[7] + 0.2).abs() < 1e-15);
        assert_eq!(m[12..], [0.0, 0.0, 0.0, 1.0]);
        let q = from_row_major(&m);
        let (t, r) = pose_error(&p, &q);
        assert!(t < 1e-12 && r < 1e-9);
    }

    /// A damaged matrix is no pose, and projecting one never hangs
    /// (entries of 1e300 looped for ever inside nalgebra's projection).
    #[test]
    fn damaged_matrices_are_not_rigid_and_never_hang() {
        let mut m = to_row_major(&Pose::identity());
        assert!(is_rigid(&m));
        m[0] = 1e300;
        assert!(!is_rigid(&m));
        let p = from_row_major(&m);
        assert!(p.rotation.coords.iter().all(|x| x.is_finite()));
        m[0] = f64::NAN;
        assert!(!is_rigid(&m));
        let mut bottom = to_row_major(&Pose::identity());
        bottom[12] = 1.0;
        assert!(!is_rigid(&bottom));
    }

    #[test]
    fn pose_error_measures_angle_in_degrees() {
        let a = Pose::identity();
        let b = Pose::new(
            Vector3::new(0.0, 0.0, 0.01),
            Vector3::new(0.0, 0.0, 0.1f64.to_radians()),
        );
        let (t, r) = pose_error(&a, &b);
        assert!((t - 0.01).abs() < 1e-12);
        assert!((r - 0.1).abs() < 1e-9);
    }
}
