//! Thin parts that a stereo camera's depth loses, found again from the
//! masks.
//!
//! An active stereo matcher cannot resolve a structure a few pixels wide
//! (a mug's handle, a hook): its pixels come back as holes, while the
//! segmentation, which works on colour, still labels them. Without those
//! points a mug is a cylinder, and the grasp on its handle is a guess at
//! its yaw. Each labelled pixel without depth is a ray on which the part
//! lies, between the nearest and farthest readings of its label around it.
//! Along that ray the depth is chosen where the other cameras agree: where
//! they label the point with the same part (as a surface they measured
//! there, or as a hole of their own), and not where they see through it.
//! A pixel no other camera can judge takes the median of its label's
//! readings around it (a hole on a smooth face); one that every depth on
//! the ray contradicts stays a hole.

use crate::perception::View;

/// Radius of the neighbourhood whose readings of the label bound a hole's
/// ray, pixels: a handle 4-8 px wide at 320x240, from its body.
const RADIUS: i64 = 6;
/// How far the ray reaches beyond the label's readings around it, metres:
/// a handle stands up to 3 cm off its body.
const BEYOND: f32 = 0.03;
/// Depth step along the ray, metres: half the 4 mm voxel.
const STEP: f32 = 0.002;
/// Same-surface tolerance along another camera's ray, metres.
const SURFACE: f32 = 0.008;

/// Fills, in every view, the depth of labelled pixels that have none, as
/// the module says. Returns how many pixels were filled per view; only
/// pixels that had no reading change.
///
/// Only views flagged in `lossy` are filled (the cameras that spread
/// edges, [`View::edge_spread_share`]: stereo): a camera that measures
/// each pixel on its own loses no thin part, and its holes (a rim seen
/// edge-on, a dark patch) are better left empty than guessed.
pub fn recover(views: &mut [View], lossy: &[bool]) -> Vec<usize> {
    let fills: Vec<Vec<(usize, f32)>> = (0..views.len())
        .map(|a| {
            if lossy.get(a) == Some(&true) {
                fills(views, a)
            } else {
                Vec::new()
            }
        })
        .collect();
    fills
        .into_iter()
        .enumerate()
        .map(|(a, f)| {
            for &(i, z) in &f {
                views[a].depth[i] = z;
            }
            f.len()
        })
        .collect()
}

/// The (pixel, depth) pairs [`recover`] fills in view `a`.
fn fills(views: &[View], a: usize) -> Vec<(usize, f32)> {
    let view = &views[a];
    let w = view.width as i64;
    let mut out = Vec::new();
    let mut around: Vec<f32> = Vec::new();
    for i in 0..view.depth.len() {
        let id = view.ids[i];
        if id == 0 || view.depth[i] > 0.0 {
            continue;
        }
        let (u, v) = ((i as i64) % w, (i as i64) / w);
        around.clear();
        around.extend(
            view.window_of(u, v, RADIUS)
                .filter(|&j| view.ids[j] == id && view.depth[j] > 0.0)
                .map(|j| view.depth[j]),
        );
        if around.len() < 3 {
            continue;
        }
        around.sort_by(f32::total_cmp);
        let median = around[around.len() / 2];
        let (lo, hi) = ((around[0] - BEYOND).max(0.05), around[around.len() - 1] + BEYOND);
        // (score, -distance from the median): the most cameras agreeing,
        // then the depth nearest the label's readings around.
        let mut best: Option<(i32, f32, f32)> = None;
        let mut judged = false;
        let mut z = lo;
        while z <= hi {
            let p = view.pose * view.ray_point(u as f64, v as f64, z as f64);
            let (mut support, mut against) = (0i32, 0i32);
            for (b, other) in views.iter().enumerate() {
                if b == a {
                    continue;
                }
                match other.vote(&p, id) {
                    Vote::Support => support += 1,
                    Vote::Against => against += 1,
                    Vote::None => {}
                }
            }
            judged |= support + against > 0;
            let score = support - 2 * against;
            let key = (score, -(z - median).abs());
            if best.is_none_or(|(s, d, _)| key > (s, d)) {
                best = Some((key.0, key.1, z));
            }
            z += STEP;
        }
        match best {
            Some((s, _, z)) if s > 0 => out.push((i, z)),
            _ if !judged => out.push((i, median)),
            _ => {}
        }
    }
    out
}

/// What another camera says of a world point said to be on part `id`.
enum Vote {
    /// It labels the point `id`, measured there or lost there too.
    Support,
    /// It sees through the point (every reading around is farther).
    Against,
    /// Out of its view, or occluded.
    None,
}

impl View {
    fn vote(&self, p: &nalgebra::Point3<f64>, id: u32) -> Vote {
        let Some((u, v, zp)) = self.project(p) else {
            return Vote::None;
        };
        let mut all_farther = true;
        let mut any = false;
        for j in self.window_of(u, v, 1) {
            let z = self.depth[j];
            if self.ids[j] == id && (z <= 0.0 || (z - zp).abs() <= SURFACE) {
                return Vote::Support;
            }
            if z > 0.0 {
                any = true;
                all_farther &= z > zp + SURFACE;
            } else {
                all_farther = false;
            }
        }
        if any && all_farther {
            Vote::Against
        } else {
            Vote::None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::fixtures::{cameras, scene, view};
    use nalgebra::{Point3, Vector3};

    /// A bar 1 cm thick standing 2.5 cm out of the cube's side, as a mug's
    /// handle stands out of its body (the cube's label).
    const BAR: ([f64; 3], [f64; 3]) = ([0.03, -0.005, 0.015], [0.055, 0.005, 0.045]);

    fn with_bar(eye: &Point3<f64>, d: &Vector3<f64>) -> (f32, u32) {
        let (z, id) = scene(eye, d);
        let (lo, hi) = BAR;
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for k in 0..3 {
            let (a, b) = ((lo[k] - eye[k]) / d[k], (hi[k] - eye[k]) / d[k]);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        if t0 <= t1 && t0 > 0.0 && t0 < z as f64 {
            (t0 as f32, 5)
        } else {
            (z, id)
        }
    }

    /// Distance of a world point from the bar, metres.
    fn off_bar(p: &Point3<f64>) -> f64 {
        let (lo, hi) = BAR;
        (0..3)
            .map(|k| (lo[k] - p[k]).max(p[k] - hi[k]).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn a_handle_one_camera_lost_is_found_where_the_others_measure_it() {
        let origins = [[0.5, 0.0, 0.4], [-0.3, 0.4, 0.4], [-0.3, -0.4, 0.4]];
        let mut views: Vec<View> = origins.iter().map(|&o| view(o, with_bar)).collect();
        let without = view(origins[0], scene);
        // The bar's pixels in camera 0: labelled, depth lost. It stands
        // toward camera 0, 2.5 cm in front of the side behind it, so the
        // label's median around would put it on that side.
        let mut lost = vec![Vec::new(); views.len()];
        for i in 0..views[0].depth.len() {
            if (views[0].depth[i] - without.depth[i]).abs() > 1e-4 {
                views[0].depth[i] = 0.0;
                lost[0].push(i);
            }
        }
        let all: usize = lost.iter().map(Vec::len).sum();
        assert!(all > 30, "the bar is seen: {all} pixels");
        recover(&mut views, &[true, true, true]);
        let (mut found, mut near) = (0, 0);
        for (v, lost) in views.iter().zip(&lost) {
            for &i in lost {
                let Some(p) = v.point(i) else { continue };
                found += 1;
                near += usize::from(off_bar(&p) < 0.006);
            }
        }
        assert!(5 * found >= 4 * all, "{found} of {all} lost pixels filled");
        assert!(
            5 * near >= 4 * found,
            "{near} of {found} filled points within 6 mm of the bar"
        );
    }

    #[test]
    fn holes_in_a_label_are_filled_where_the_other_cameras_see_the_part() {
        let mut views = cameras();
        let truth = views[0].depth.clone();
        // A 3x3 px patch of the cube lost to camera 0's depth, still labelled.
        let w = views[0].width;
        let c = (0..truth.len())
            .find(|&i| {
                let (u, v) = (i % w, i / w);
                u > 4
                    && v > 4
                    && (0..9).all(|k| views[0].ids[(v + k / 3 - 1) * w + u + k % 3 - 1] == 5)
                    && views[0].ids[(v + 3) * w + u] == 5
            })
            .expect("an inner cube pixel");
        let lost: Vec<usize> = (0..9)
            .map(|k| (c / w + k / 3 - 1) * w + c % w + k % 3 - 1)
            .collect();
        for &i in &lost {
            views[0].depth[i] = 0.0;
        }
        let mut untouched = cameras();
        for &i in &lost {
            untouched[0].depth[i] = 0.0;
        }
        assert_eq!(
            recover(&mut untouched, &[false, true, true])[0],
            0,
            "a camera that loses no thin part is left as it is"
        );
        let filled = recover(&mut views, &[true, true, true]);
        assert_eq!(filled[0], lost.len());
        // Along the ray the other cameras agree within their surface
        // tolerance, and the pick nearest the label's readings around may
        // sit anywhere in it: within that tolerance and a step of the face.
        for &i in &lost {
            assert!(
                (views[0].depth[i] - truth[i]).abs() < SURFACE + 2.0 * STEP,
                "pixel {i}: {} against {}",
                views[0].depth[i],
                truth[i]
            );
        }
    }
}
