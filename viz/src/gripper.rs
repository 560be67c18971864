//! A gripper drawn as the grasp literature draws it: a fork of a few
//! lines (stem, palm, two fingers) spanning the model's extent. A dense
//! mesh at every pose hides the very scene it acts on; the fork shows the
//! pose and the opening and lets the parts show through.

use mp_library::PointCloud;

/// The fork in the TCP frame (z: approach, y: the fingers' closing
/// direction), from the model's extent, or a 9 cm × 8 cm default.
pub fn outline(model: Option<&PointCloud>) -> Vec<Vec<[f32; 3]>> {
    let (mut y0, mut y1, mut z0, mut z1) = (-0.045f32, 0.045f32, -0.08f32, 0.0f32);
    if let Some(m) = model.filter(|m| !m.points.is_empty()) {
        let ext = |k: usize| {
            m.points
                .iter()
                .map(|p| p[k])
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
                    (lo.min(v), hi.max(v))
                })
        };
        (y0, y1) = ext(1);
        (z0, z1) = ext(2);
    }
    let stem = (z1 - z0).max(0.01) * 0.6;
    vec![
        vec![[0.0, 0.0, z0 - stem], [0.0, 0.0, z0]],
        vec![[0.0, y0, z1], [0.0, y0, z0], [0.0, y1, z0], [0.0, y1, z1]],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fork_spans_the_models_fingers_and_ends_at_their_tips() {
        let model = PointCloud::from_points(vec![[0.0, -0.04, -0.1], [0.0, 0.05, -0.02], [0.01, 0.0, -0.06]]);
        let strips = outline(Some(&model));
        let fingers = &strips[1];
        assert_eq!(fingers[0], [0.0, -0.04, -0.02]);
        assert_eq!(fingers[3], [0.0, 0.05, -0.02]);
        assert_eq!(fingers[1][2], -0.1);
        // The stem leaves the palm away from the tips.
        assert!(strips[0][0][2] < -0.1);
        assert_eq!(outline(None).len(), 2);
    }
}
