//! Keeping a resting part level: where both clouds rest on the same
//! horizontal surface (`RegistrationConfig::up`), a pose that tips the
//! vertical by a few degrees is noise, not a different rest. A stereo
//! rig's fattened edges and correlated depth noise tilt a 2-5 cm part by
//! 2-13° (policy-dev-stereo's block places and duck picks, against under 2° on clean
//! depth), and a tilted place pose drops a block off its partner or
//! tips a peg on the hole's rim. So a near-level pose is levelled, and
//! the refinements after it turn about the vertical only (four degrees of
//! freedom: the yaw and the translation). Off by default in the engine
//! (`RegistrationConfig::level_below`); the policy levels the object's
//! registrations, not the placement's (`PolicyConfig::level_object_below`).

use nalgebra::{DMatrix, DVector, Isometry3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3};

/// `pose` with its tilt removed: turned, about where it puts `centre`
/// (source frame), by the least rotation that takes the source's vertical
/// `us` onto the target's `ut`. The part's centre stays where the fit put
/// it, and its yaw too.
pub fn level(
    pose: &Isometry3<f64>,
    us: &Vector3<f64>,
    ut: &Vector3<f64>,
    centre: &Vector3<f64>,
) -> Isometry3<f64> {
    let Some(q) = UnitQuaternion::rotation_between(&(pose.rotation * us), ut) else {
        // Antiparallel: upside down, which is no small tilt to remove.
        return *pose;
    };
    let m = (pose * nalgebra::Point3::from(*centre)).coords;
    Translation3::from(m) * q * Translation3::from(-m) * pose
}

/// The Gauss-Newton step `x = −H⁻¹g` of a system whose first three
/// unknowns are a rotation vector, with that rotation held to turn about
/// `axis` where one is given (the step is solved in the reduced unknowns
/// `(θ, rest)` with rotation `θ·axis`, and returned in the full ones).
/// `None` where the system is singular.
pub fn step<const N: usize>(
    h: &SMatrix<f64, N, N>,
    g: &SVector<f64, N>,
    axis: Option<&Vector3<f64>>,
) -> Option<SVector<f64, N>> {
    let Some(a) = axis else {
        let ch = h.cholesky()?;
        return Some(-ch.solve(g));
    };
    // x = P·z, P's first column the axis in the rotation's rows, then
    // the identity on the other unknowns.
    let m = N - 2;
    let mut p = DMatrix::<f64>::zeros(N, m);
    p[(0, 0)] = a.x;
    p[(1, 0)] = a.y;
    p[(2, 0)] = a.z;
    for k in 3..N {
        p[(k, k - 2)] = 1.0;
    }
    let hd = DMatrix::from_column_slice(N, N, h.as_slice());
    let gd = DVector::from_column_slice(g.as_slice());
    let pt = p.transpose();
    let z = -(&pt * &hd * &p).cholesky()?.solve(&(&pt * gd));
    let x = p * z;
    Some(SVector::<f64, N>::from_column_slice(x.as_slice()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pose tipped 5° about x and turned 30° about z, levelled: the
    /// vertical maps to itself, the yaw is kept, and the centre stays.
    #[test]
    fn levelling_keeps_the_yaw_and_the_centre() {
        let up = Vector3::z();
        let tip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 5f64.to_radians());
        let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians());
        let pose = Isometry3::from_parts(Translation3::new(0.1, -0.2, 0.05), tip * yaw);
        let c = Vector3::new(0.01, 0.02, 0.03);
        let l = level(&pose, &up, &up, &c);
        assert!((l.rotation * up - up).norm() < 1e-12);
        let heading = |q: &UnitQuaternion<f64>| {
            let x = q * Vector3::x();
            x.y.atan2(x.x).to_degrees()
        };
        assert!(
            (heading(&l.rotation) - 30.0).abs() < 0.2,
            "{}",
            heading(&l.rotation)
        );
        assert!(((l * nalgebra::Point3::from(c)) - (pose * nalgebra::Point3::from(c))).norm() < 1e-12);
    }

    /// A step held to an axis turns about that axis only, and solves the
    /// reduced system exactly (a least-squares fit of yaw and translation
    /// where the full system would also tip).
    #[test]
    fn a_held_step_turns_about_its_axis() {
        let mut h = SMatrix::<f64, 6, 6>::identity();
        h[(0, 3)] = 0.2;
        h[(3, 0)] = 0.2;
        let g = SVector::<f64, 6>::from_column_slice(&[0.3, -0.2, 0.1, 0.05, 0.0, -0.1]);
        let free = step(&h, &g, None).unwrap();
        assert!(free[0].abs() > 1e-3, "the free step tips");
        let x = step(&h, &g, Some(&Vector3::z())).unwrap();
        assert!(x[0] == 0.0 && x[1] == 0.0, "held to z: {x:?}");
        // The reduced solve's residual is orthogonal to the reduced space.
        let r = h * x + g;
        for k in [2, 3, 4, 5] {
            assert!(r[k].abs() < 1e-12, "{k}: {}", r[k]);
        }
    }
}
