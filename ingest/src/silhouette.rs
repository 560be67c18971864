//! The cameras' slide along the table, found from the parts' silhouettes.
//!
//! [`crate::alignment`] pulls the cameras together on the surfaces they
//! share, but the table is one plane: a slide along it is pinned only by
//! parts' sides seen by two cameras, and a stereo camera fattens exactly
//! those. On a foreign stereo rig the cameras still disagreed by 3-11 mm
//! across the table after it. The masks pin that slide instead: every
//! point of a part, on a side a camera sees or not, projects inside that
//! camera's silhouette of the part, so each camera is slid along the table
//! to where its parts' points fall inside the others' masks, and theirs
//! inside its own. A mask that bleeds does so on every side alike and
//! leaves the best slide where it was. The mean slide is removed, as the
//! surface alignment removes its mean: only the cameras' disagreement is
//! observable.

use nalgebra::{Point3, Translation3, Vector3};
use rayon::prelude::*;

use crate::perception::View;

/// Labelled points sampled per camera.
const SAMPLES: usize = 1500;
/// Slides searched, metres: a coarse grid, then a fine one about its best.
const COARSE: (f64, i64) = (0.002, 6);
const FINE: (f64, i64) = (0.0005, 4);
/// Coordinate-ascent sweeps over the cameras.
const SWEEPS: usize = 3;
/// A point is hidden from a camera that sees a surface this much nearer
/// where it projects, metres.
const HIDDEN: f64 = 0.01;
/// A slide larger than this is not a calibration error; none is applied.
const MAX_SLIDE: f64 = 0.015;

/// A camera's sampled labelled points in the world, with their labels.
struct Sample {
    points: Vec<Point3<f64>>,
    ids: Vec<u32>,
}

fn sample(view: &View) -> Sample {
    let labelled: Vec<usize> = (0..view.depth.len())
        .filter(|&i| view.ids[i] != 0 && view.depth[i] > 0.0)
        .collect();
    let stride = labelled.len().div_ceil(SAMPLES).max(1);
    let mut s = Sample {
        points: Vec::new(),
        ids: Vec::new(),
    };
    for &i in labelled.iter().step_by(stride) {
        if let Some(p) = view.point(i) {
            s.points.push(p);
            s.ids.push(view.ids[i]);
        }
    }
    s
}

/// Per label, a view's signed distance to its mask's outline in pixels
/// (positive inside), so that a point's agreement with a mask varies
/// smoothly with a slide under a pixel, not in whole-pixel steps.
struct Field {
    width: usize,
    height: usize,
    labels: std::collections::BTreeMap<u32, Vec<f32>>,
}

/// Signed distances beyond this many pixels count as this many: a point
/// far outside a mask is one wrong point, not a heavier one.
const CLAMP: f32 = 3.0;

impl Field {
    fn new(view: &View) -> Self {
        let (w, h) = (view.width, view.height);
        let mut labels = std::collections::BTreeMap::new();
        let ids: std::collections::BTreeSet<u32> = view.ids.iter().copied().filter(|&i| i != 0).collect();
        for id in ids {
            let inside = chamfer(w, h, |i| view.ids[i] != id);
            let outside = chamfer(w, h, |i| view.ids[i] == id);
            let sd = (0..w * h)
                .map(|i| {
                    if view.ids[i] == id {
                        (inside[i] - 0.5).min(CLAMP)
                    } else {
                        -(outside[i] - 0.5).min(CLAMP)
                    }
                })
                .collect();
            labels.insert(id, sd);
        }
        Field {
            width: w,
            height: h,
            labels,
        }
    }

    /// The signed distance of label `id` at sub-pixel (u, v), bilinear.
    fn at(&self, id: u32, u: f64, v: f64) -> Option<f32> {
        let sd = self.labels.get(&id)?;
        let (u0, v0) = (u.floor(), v.floor());
        if u0 < 0.0 || v0 < 0.0 || u0 + 1.0 >= self.width as f64 || v0 + 1.0 >= self.height as f64 {
            return None;
        }
        let (fu, fv) = ((u - u0) as f32, (v - v0) as f32);
        let i = v0 as usize * self.width + u0 as usize;
        let top = sd[i] * (1.0 - fu) + sd[i + 1] * fu;
        let bottom = sd[i + self.width] * (1.0 - fu) + sd[i + self.width + 1] * fu;
        Some(top * (1.0 - fv) + bottom * fv)
    }
}

/// Two-pass chamfer distance (1, √2) to the nearest pixel where `zero`.
fn chamfer(w: usize, h: usize, zero: impl Fn(usize) -> bool) -> Vec<f32> {
    let big = (w + h) as f32;
    let mut d: Vec<f32> = (0..w * h).map(|i| if zero(i) { 0.0 } else { big }).collect();
    let diag = std::f32::consts::SQRT_2;
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let mut x = d[i];
            if u > 0 {
                x = x.min(d[i - 1] + 1.0);
            }
            if v > 0 {
                x = x.min(d[i - w] + 1.0);
                if u > 0 {
                    x = x.min(d[i - w - 1] + diag);
                }
                if u + 1 < w {
                    x = x.min(d[i - w + 1] + diag);
                }
            }
            d[i] = x;
        }
    }
    for v in (0..h).rev() {
        for u in (0..w).rev() {
            let i = v * w + u;
            let mut x = d[i];
            if u + 1 < w {
                x = x.min(d[i + 1] + 1.0);
            }
            if v + 1 < h {
                x = x.min(d[i + w] + 1.0);
                if u + 1 < w {
                    x = x.min(d[i + w + 1] + diag);
                }
                if u > 0 {
                    x = x.min(d[i + w - 1] + diag);
                }
            }
            d[i] = x;
        }
    }
    d
}

/// How far outside `view`'s masks of their own labels `s`'s points moved
/// by `by` land (summed, in pixels, clamped), and over how many points it can
/// judge: those it does not see something else in front of.
fn inside(s: &Sample, by: &Vector3<f64>, view: &View, field: &Field) -> (f64, usize) {
    let (mut sum, mut judged) = (0.0f64, 0usize);
    for (p, &id) in s.points.iter().zip(&s.ids) {
        let Some((u, v, depth)) = view.project_subpixel(&(p + by)) else {
            continue;
        };
        let (ur, vr) = (u.round(), v.round());
        if ur < 0.0 || vr < 0.0 || ur >= view.width as f64 || vr >= view.height as f64 {
            continue;
        }
        // Hidden there: the camera sees another surface well in front.
        let j = vr as usize * view.width + ur as usize;
        if view.ids[j] != id && view.depth[j] > 0.0 && (view.depth[j] as f64) < depth - HIDDEN {
            continue;
        }
        if let Some(d) = field.at(id, u, v) {
            // Only outside counts: a point deep inside a silhouette is no
            // better than one just inside, or the points one camera sees
            // (its sides of a part) would pull it toward the others' middles.
            // Within half a pixel outside is the raster's own error.
            sum += (d + 0.5).min(0.0) as f64;
            judged += 1;
        }
    }
    (sum, judged)
}

/// Slides every view's pose along the table (world x, y) so that the
/// cameras' silhouettes agree, as the module says. Returns the slides
/// applied, or `None` when there is nothing to align or a slide looks
/// wrong (nothing moves then).
pub fn align(views: &mut [View]) -> Option<Vec<Vector3<f64>>> {
    if views.len() < 2 {
        return None;
    }
    let samples: Vec<Sample> = views.iter().map(sample).collect();
    let fields: Vec<Field> = views.par_iter().map(Field::new).collect();
    if samples.iter().any(|s| s.points.len() < 50) {
        return None;
    }
    let mut slide = vec![Vector3::zeros(); views.len()];
    // Agreement of camera b slid by `s` with the others as they stand:
    // its points in their masks, and theirs in its own.
    let agreement = |slide: &[Vector3<f64>], b: usize, s: &Vector3<f64>| -> f64 {
        let mut total = 0.0;
        for a in 0..views.len() {
            if a == b {
                continue;
            }
            let (h1, j1) = inside(&samples[b], &(s - slide[a]), &views[a], &fields[a]);
            let (h2, j2) = inside(&samples[a], &(slide[a] - s), &views[b], &fields[b]);
            total += h1 / j1.max(1) as f64 + h2 / j2.max(1) as f64;
        }
        total
    };
    for _ in 0..SWEEPS {
        for b in 0..views.len() {
            let mut best = slide[b];
            for (step, reach) in [COARSE, FINE] {
                let centre = best;
                let candidates: Vec<Vector3<f64>> = (-reach..=reach)
                    .flat_map(|i| (-reach..=reach).map(move |j| (i, j)))
                    .map(|(i, j)| centre + Vector3::new(i as f64 * step, j as f64 * step, 0.0))
                    .collect();
                let scores: Vec<f64> = candidates.par_iter().map(|s| agreement(&slide, b, s)).collect();
                // The best, and of equals the smallest slide (candidates
                // are in a fixed order, so any thread count agrees).
                let mut k_best = 0;
                for k in 1..candidates.len() {
                    let better = scores[k] > scores[k_best] + 1e-12
                        || ((scores[k] - scores[k_best]).abs() <= 1e-12
                            && candidates[k].norm() < candidates[k_best].norm());
                    if better {
                        k_best = k;
                    }
                }
                best = candidates[k_best];
            }
            slide[b] = best;
        }
    }
    let mean = slide.iter().sum::<Vector3<f64>>() / slide.len() as f64;
    for s in slide.iter_mut() {
        *s -= mean;
    }
    if slide.iter().any(|s| s.norm() > MAX_SLIDE) {
        return None;
    }
    for (v, s) in views.iter_mut().zip(&slide) {
        v.pose = Translation3::from(*s) * v.pose;
    }
    Some(slide)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::fixtures::cameras;

    #[test]
    fn a_camera_slid_3_mm_along_the_table_is_brought_back_within_1_mm() {
        let truth = cameras();
        let mut views = cameras();
        // Camera 1's recorded pose is 3 mm off along the table: its points
        // land 3 mm off in the world.
        let off = Vector3::new(0.003, -0.0015, 0.0);
        views[1].pose = Translation3::from(off) * views[1].pose;
        let slides = align(&mut views).expect("aligned");
        // Only the cameras' disagreement is observable: compare camera 1
        // with the others after removing the mean.
        let err = |k: usize| (views[k].pose.translation.vector - truth[k].pose.translation.vector).xy();
        let mean = (err(0) + err(1) + err(2)) / 3.0;
        for k in 0..3 {
            let e = (err(k) - mean).norm();
            assert!(
                e < 0.001,
                "camera {k} is {:.2} mm off its fellows ({slides:?})",
                e * 1e3
            );
        }
        let before = (off.xy() - off.xy() / 3.0).norm();
        assert!(before > 0.002, "the error was there: {:.2} mm", before * 1e3);
    }

    #[test]
    fn calibrated_cameras_are_left_where_they_are() {
        let mut views = cameras();
        let before: Vec<_> = views.iter().map(|v| v.pose).collect();
        align(&mut views);
        for (v, p) in views.iter().zip(&before) {
            let d = (v.pose.translation.vector - p.translation.vector).norm();
            assert!(d < 5e-4, "moved {:.2} mm", d * 1e3);
        }
    }
}
