//! A still scene's frames of one camera, fused into one depth image.
//!
//! Before each step the parts rest while the cameras keep recording, so a
//! camera sees the same surfaces several times with independent noise. An
//! active stereo camera's noise is a few millimetres and smooth over its
//! matching window, and its holes flicker at their borders: a per-pixel
//! median over those frames halves the one and fills some of the other,
//! from readings that were really made.
//!
//! A frame's reading joins a pixel's median only where that frame's mask
//! gives the pixel the reference frame's label, so a gripper passing
//! through the view, or a part not yet at rest, does not mix surfaces. Of an
//! even count the median is the mean of the two middle readings when they
//! are of one surface, and the farther of them when they are not: at an
//! edge it picks one surface, never a depth between two, and there a
//! stereo matcher's error is the nearer surface spread over the farther.

use crate::perception::View;

/// Frames fused per camera, the reference included: a 5 Hz camera gives 5
/// or 6 within [`SPAN`], a 30 Hz one is cut at this many.
pub const MAX_FRAMES: usize = 8;

/// How far after the requested time frames are taken, nanoseconds. The
/// parts rest for at least this long after each observation time (the
/// start of the recording, or half a second after a release: an expert
/// reaches the next part in no less than a second and a half). A gripper
/// moving in the view meanwhile is left out by its label.
pub const SPAN: u64 = 1_000_000_000;

/// A frame whose camera moved more than this (metres, or radians) from the
/// reference's pose is not of the same view (a wrist camera).
const SAME_POSE: f64 = 1e-3;

/// Replaces `reference`'s depth by the per-pixel median over it and
/// `others` (frames of the same camera). Returns how many frames joined.
pub fn fuse(reference: &mut View, others: &[View]) -> usize {
    let joined: Vec<&View> = others
        .iter()
        .filter(|o| {
            o.width == reference.width
                && o.height == reference.height
                && o.depth.len() == reference.depth.len()
                && o.ids.len() == reference.ids.len()
                && same_pose(o, reference)
        })
        .take(MAX_FRAMES - 1)
        .collect();
    if joined.is_empty() {
        return 1;
    }
    let mut readings: Vec<f32> = Vec::with_capacity(MAX_FRAMES);
    for i in 0..reference.depth.len() {
        readings.clear();
        let id = reference.ids[i];
        if reference.depth[i] > 0.0 {
            readings.push(reference.depth[i]);
        }
        readings.extend(
            joined
                .iter()
                .filter(|o| o.ids[i] == id && o.depth[i] > 0.0)
                .map(|o| o.depth[i]),
        );
        if readings.is_empty() {
            continue;
        }
        readings.sort_by(f32::total_cmp);
        reference.depth[i] = median(&readings);
    }
    1 + joined.len()
}

/// Two readings further apart than this (metres) are of two surfaces.
const ONE_SURFACE: f32 = 0.01;

/// The median of sorted readings, as the module says.
fn median(sorted: &[f32]) -> f32 {
    let n = sorted.len();
    let hi = sorted[n / 2];
    if n % 2 == 1 {
        return hi;
    }
    let lo = sorted[n / 2 - 1];
    if hi - lo <= ONE_SURFACE {
        0.5 * (lo + hi)
    } else {
        hi
    }
}

fn same_pose(a: &View, b: &View) -> bool {
    let d = a.pose.inverse() * b.pose;
    d.translation.vector.norm() <= SAME_POSE && d.rotation.angle() <= SAME_POSE
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::fixtures::cameras;

    #[test]
    fn the_median_keeps_the_reference_label_and_fills_holes() {
        let mut reference = cameras().remove(0);
        let n = reference.depth.len();
        let truth = reference.depth.clone();
        let cube = (0..n).find(|&i| reference.ids[i] == 5).unwrap();
        let table = (0..n).find(|&i| reference.ids[i] == 0 && truth[i] > 0.0).unwrap();
        // Three noisy frames; in one, something else covers the cube pixel
        // at 10 cm; the reference has a hole at the table pixel.
        let mut others: Vec<View> = (0..3).map(|_| cameras().remove(0)).collect();
        for (k, o) in others.iter_mut().enumerate() {
            for z in o.depth.iter_mut() {
                *z += 0.001 * (k as f32 - 1.0);
            }
        }
        others[2].depth[cube] = 0.10;
        others[2].ids[cube] = 9;
        reference.depth[table] = 0.0;
        assert_eq!(fuse(&mut reference, &others), 4);
        assert!(
            (reference.depth[cube] - truth[cube]).abs() < 1e-6,
            "the other label is left out"
        );
        assert!(
            (reference.depth[table] - truth[table]).abs() < 1.5e-3,
            "the hole is filled from the others"
        );
    }

    #[test]
    fn an_even_count_averages_one_surface_and_picks_the_farther_of_two() {
        assert_eq!(median(&[0.500, 0.502]), 0.501);
        assert_eq!(median(&[0.40, 0.50]), 0.50);
        assert_eq!(median(&[0.40, 0.45, 0.50]), 0.45);
    }

    #[test]
    fn a_frame_of_a_moved_camera_is_not_fused() {
        let mut reference = cameras().remove(0);
        let before = reference.depth.clone();
        let mut moved = cameras().remove(0);
        moved.pose *= nalgebra::Translation3::new(0.01, 0.0, 0.0);
        moved.depth.iter_mut().for_each(|z| *z += 0.05);
        assert_eq!(fuse(&mut reference, &[moved]), 1);
        assert_eq!(reference.depth, before);
    }
}
