//! The cameras' colours brought to one exposure and white balance, on the
//! surfaces they all see.
//!
//! Each camera of a real rig settles its own auto exposure and white
//! balance, so one surface is recorded a few tens of per cent brighter or
//! bluer by one camera than by the next. Fused, a part's colours then
//! change with the camera that saw each point, not with its print: the
//! print's comparison (`Level::albedo` in the engine) reads the seams
//! between cameras as a print, and can prefer a part's wrong turn.
//!
//! A gain is the same factor on every pixel of a camera's channel, so two
//! cameras' readings of one surface point differ by the ratio of their
//! gains: the median log ratio over every point two cameras both see (the
//! table, the parts) gives it, and a least-squares solve over the pairs
//! gives each camera's gain. Only the cameras' disagreement is
//! observable, not the rig's exposure as a whole, so the mean gain is
//! kept. Cameras that agree within [`MATCHED`] are left as recorded, so a
//! rig of matched cameras reads as before. The gains are read anew at
//! every observation, from what that scene shows.

use nalgebra::{DMatrix, DVector};

use crate::perception::View;

/// Pixel stride of the points compared: every third pixel still gives
/// thousands of shared points per pair at 320 × 240, at a third of the
/// cost.
const STRIDE: usize = 3;
/// A point and the other camera's reading at its pixel this close in
/// that camera's depth (metres) are one surface point, not an occluder.
const SAME_POINT: f32 = 0.004;
/// Shared points below which a pair of cameras says nothing.
const MIN_SHARED: usize = 200;
/// Channel values outside these are too dark to hold a ratio or clipped.
const DARK: u8 = 16;
const BRIGHT: u8 = 240;
/// Log gains under this, on every camera and channel, are a matched rig:
/// what the cameras' own views of one surface differ by (its texture
/// sampled at other pixels, the noise) when their gains are equal.
const MATCHED: f64 = 0.04;
/// Log gains over this are not an exposure (a factor of e): the views
/// disagree for another reason, and are left as recorded.
const MAX_LOG_GAIN: f64 = 1.0;

/// Median log ratios per channel of `a`'s colours over `b`'s at the points
/// both see, if they share enough.
fn pair_ratio(a: &View, b: &View) -> Option<[f64; 3]> {
    let (ca, cb) = (a.rgb.as_ref()?, b.rgb.as_ref()?);
    let mut logs: [Vec<f64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    for i in (0..a.depth.len()).step_by(STRIDE) {
        let Some(p) = a.point(i) else { continue };
        let Some((u, v, zp)) = b.project(&p) else { continue };
        let j = v as usize * b.width + u as usize;
        let (Some(&zb), Some(x), Some(y)) = (b.depth.get(j), ca.get(i), cb.get(j)) else {
            continue;
        };
        if zb <= 0.0 || (zb - zp).abs() > SAME_POINT {
            continue;
        }
        if (0..3).any(|k| !(DARK..=BRIGHT).contains(&x[k]) || !(DARK..=BRIGHT).contains(&y[k])) {
            continue;
        }
        for k in 0..3 {
            logs[k].push((x[k] as f64).ln() - (y[k] as f64).ln());
        }
    }
    if logs[0].len() < MIN_SHARED {
        return None;
    }
    Some(logs.map(|mut l| {
        l.sort_by(f64::total_cmp);
        l[l.len() / 2]
    }))
}

/// Each camera's log gain per channel against the rig's mean, from the
/// pairs that share points. A camera without colours has none to balance
/// (its gain is left at zero) and no say in the others'. `None` where the
/// coloured cameras are not linked by shared points into one rig.
pub fn gains(views: &[View]) -> Option<Vec<[f64; 3]>> {
    let coloured: Vec<usize> = (0..views.len()).filter(|&i| views[i].rgb.is_some()).collect();
    let n = coloured.len();
    if n < 2 {
        return None;
    }
    let mut pairs = Vec::new();
    for a in 0..n {
        for b in a + 1..n {
            if let Some(d) = pair_ratio(&views[coloured[a]], &views[coloured[b]]) {
                pairs.push((a, b, d));
            }
        }
    }
    // Linked: every camera reaches the first through shared points.
    let mut linked = vec![false; n];
    linked[0] = true;
    for _ in 0..n {
        for &(a, b, _) in &pairs {
            if linked[a] || linked[b] {
                linked[a] = true;
                linked[b] = true;
            }
        }
    }
    if !linked.iter().all(|&l| l) {
        return None;
    }
    // l_a - l_b = d_ab in the least-squares sense, the mean held at zero
    // (the all-ones term): the graph Laplacian made definite.
    let mut m = DMatrix::<f64>::from_element(n, n, 1.0);
    for &(a, b, _) in &pairs {
        m[(a, a)] += 1.0;
        m[(b, b)] += 1.0;
        m[(a, b)] -= 1.0;
        m[(b, a)] -= 1.0;
    }
    let chol = m.cholesky()?;
    let mut out = vec![[0.0; 3]; views.len()];
    for k in 0..3 {
        let mut rhs = DVector::<f64>::zeros(n);
        for &(a, b, d) in &pairs {
            rhs[a] += d[k];
            rhs[b] -= d[k];
        }
        let l = chol.solve(&rhs);
        for (&i, x) in coloured.iter().zip(l.iter()) {
            out[i][k] = *x;
        }
    }
    Some(out)
}

/// Brings every view's colours to the rig's mean exposure and white
/// balance (see the module). Returns the log gains taken out, or `None`
/// where the views were left as recorded (matched, unlinked, or beyond an
/// exposure).
pub fn balance(views: &mut [View]) -> Option<Vec<[f64; 3]>> {
    let g = gains(views)?;
    let worst = g.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
    if !(MATCHED..=MAX_LOG_GAIN).contains(&worst) {
        return None;
    }
    for (v, l) in views.iter_mut().zip(&g) {
        let scale = l.map(|x| (-x).exp());
        if let Some(rgb) = v.rgb.as_mut() {
            for px in rgb.iter_mut() {
                for k in 0..3 {
                    px[k] = (px[k] as f64 * scale[k]).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    Some(g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::fixtures::cameras;

    /// The fixture's cameras with the scene's colours: a table of a
    /// checker of two browns, a red cube and a blue cylinder, each camera
    /// recording them through its own gains.
    fn coloured(gains: &[[f64; 3]]) -> Vec<View> {
        let mut views = cameras();
        for (v, g) in views.iter_mut().zip(gains) {
            let rgb = (0..v.depth.len())
                .map(|i| {
                    let base = match (v.ids[i], v.point(i)) {
                        (5, _) => [180.0, 40.0, 40.0],
                        (6, _) => [40.0, 60.0, 170.0],
                        (_, Some(p)) if ((p.x * 20.0).floor() + (p.y * 20.0).floor()) as i64 % 2 == 0 => {
                            [150.0, 110.0, 80.0]
                        }
                        _ => [110.0, 80.0, 60.0],
                    };
                    [0, 1, 2].map(|k| (base[k] * g[k]).round().clamp(0.0, 255.0) as u8)
                })
                .collect();
            v.rgb = Some(rgb);
        }
        views
    }

    #[test]
    fn cameras_of_their_own_exposure_are_brought_to_one() {
        let recorded = [[1.25, 1.2, 1.1], [0.85, 0.9, 1.0], [1.0, 0.95, 0.8]];
        let mut views = coloured(&recorded);
        let took = balance(&mut views).expect("the gains differ by tens of per cent");
        // What is left is the rig's mean gain, the same for every camera.
        let mean: [f64; 3] = [0, 1, 2].map(|k| recorded.iter().map(|g| g[k].ln()).sum::<f64>() / 3.0);
        for (c, (g, t)) in recorded.iter().zip(&took).enumerate() {
            for k in 0..3 {
                let left = g[k].ln() - t[k];
                assert!(
                    (left - mean[k]).abs() < 0.02,
                    "camera {c} channel {k}: {left} against {}",
                    mean[k]
                );
            }
        }
        // The cube's red, as each camera now records it, within 3 %.
        let red: Vec<[u8; 3]> = views
            .iter()
            .map(|v| {
                let i = (0..v.ids.len())
                    .find(|&i| v.ids[i] == 5)
                    .expect("the cube in view");
                v.rgb.as_ref().expect("colours")[i]
            })
            .collect();
        for k in 0..3 {
            let (lo, hi) = red
                .iter()
                .fold((255u8, 0u8), |(lo, hi), c| (lo.min(c[k]), hi.max(c[k])));
            assert!((hi as f64) <= (lo as f64) * 1.03 + 1.0, "channel {k}: {red:?}");
        }
    }

    #[test]
    fn a_camera_without_colours_is_left_out_and_unlinked_or_wild_gains_change_nothing() {
        let recorded = [[1.25, 1.2, 1.1], [0.85, 0.9, 1.0], [1.0, 0.95, 0.8]];
        // Without the third camera's colours the other two are balanced
        // between themselves.
        let mut views = coloured(&recorded);
        views[2].rgb = None;
        let g = balance(&mut views).expect("two cameras still share the table");
        assert_eq!(g[2], [0.0; 3]);
        let want = (1.25f64 / 0.85).ln() / 2.0;
        assert!((g[0][0] - want).abs() < 0.02, "{g:?}");
        // A camera that sees none of what the others see links nothing.
        let mut views = coloured(&recorded);
        views[1].pose =
            mp_library::Pose::from_parts(nalgebra::Translation3::new(5.0, 5.0, 0.4), views[1].pose.rotation);
        let before: Vec<_> = views.iter().map(|v| v.rgb.clone()).collect();
        assert!(gains(&views).is_none());
        assert!(balance(&mut views).is_none());
        assert_eq!(before, views.iter().map(|v| v.rgb.clone()).collect::<Vec<_>>());
        // Gains past a factor of e are not an exposure: left as recorded
        // (a camera at a fifth of the others' is 1.07 under their mean).
        let mut views = coloured(&[[1.0; 3], [0.2; 3], [1.0; 3]]);
        let before: Vec<_> = views.iter().map(|v| v.rgb.clone()).collect();
        assert!(gains(&views).is_some_and(|g| g.iter().flatten().any(|x| x.abs() > 1.0)));
        assert!(balance(&mut views).is_none());
        assert_eq!(before, views.iter().map(|v| v.rgb.clone()).collect::<Vec<_>>());
    }

    #[test]
    fn a_matched_rig_is_left_as_recorded() {
        let mut views = coloured(&[[1.0; 3]; 3]);
        let before: Vec<_> = views.iter().map(|v| v.rgb.clone()).collect();
        let g = gains(&views).expect("the cameras share the table");
        assert!(g.iter().flatten().all(|x| x.abs() < 0.01), "{g:?}");
        assert!(balance(&mut views).is_none());
        let after: Vec<_> = views.iter().map(|v| v.rgb.clone()).collect();
        assert_eq!(before, after);
    }
}
