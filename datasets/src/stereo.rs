//! Depth as an active stereo camera (a RealSense D4xx) returns it, made
//! from the ray-cast depth. Four effects, each after how block matching
//! over a window of pixels fails, in the order a matcher produces them:
//!
//! 1. **Thin structures lost**: a surface narrower than
//!    [`Stereo::min_width`] pixels across (a mug's handle, a rim) cannot
//!    win a matching window against what lies behind it, so it takes the
//!    farther surface's depth. Its mask, which comes from colour, still
//!    says it is there.
//! 2. **Fattened edges**: at a depth edge the nearer surface dominates the
//!    window and spreads 1 to [`Stereo::edge_spread`] pixels over the
//!    farther one; and a window that straddles the edge matches neither
//!    surface, so the pixels on both sides take a disparity between the two
//!    ([`Stereo::edge_blend`]): points in the gap, on the near side as
//!    well as the far, as a real rig's edges have them.
//! 3. **Holes**: the far surface beside a near one that the second imager
//!    cannot see (an occlusion band as wide as the disparity jump), and
//!    texture-less patches, about [`Stereo::holes`] of the image, that
//!    stay put from frame to frame and flicker only at their borders.
//! 4. **Correlated noise**: disparity error of σ = [`Stereo::sigma_px`]
//!    per pixel, averaged over the matching window so that it is smooth
//!    over [`Stereo::window`] pixels: σ_z = z² σ_d / (f B), a flat face
//!    comes out wavy rather than speckled.
//!
//! Each frame draws its noise from the frame's seed; the texture-less
//! patches from the camera's, so they are the same in every frame.

use rayon::prelude::*;

use crate::Rng;

/// An active stereo camera's parameters; the default is a D455 (95 mm
/// baseline, 0.08 px subpixel error) seen at the recording's resolution.
#[derive(Clone, Debug, PartialEq)]
pub struct Stereo {
    /// Distance between the two imagers, metres.
    pub baseline: f64,
    /// Disparity error per pixel (σ, pixels), before window averaging.
    pub sigma_px: f64,
    /// Side of the matching window, pixels: the noise's correlation length.
    pub window: usize,
    /// How far the nearer surface spreads over the farther (1 to this many
    /// pixels, drawn per pixel).
    pub edge_spread: usize,
    /// How far toward the other surface's disparity a pixel whose window
    /// straddles a depth edge moves, at most, as a multiple of the share of
    /// the window that surface covers (0 = edges stay sharp).
    pub edge_blend: f64,
    /// Structures narrower than this (pixels) take the background's depth.
    pub min_width: usize,
    /// Fraction of the image in texture-less patches without a reading.
    pub holes: f64,
}

impl Default for Stereo {
    fn default() -> Self {
        Self {
            baseline: 0.095,
            sigma_px: 0.11,
            window: 5,
            edge_spread: 2,
            edge_blend: 1.0,
            min_width: 4,
            holes: 0.03,
        }
    }
}

/// A depth jump larger than this (metres) is an edge between surfaces.
const JUMP: f32 = 0.01;

impl Stereo {
    /// `depth` (metres, 0 = none; row-major `w` × `h`) as this camera
    /// records it, for a camera of focal length `fx` (pixels).
    /// `camera_seed` fixes the texture-less patches, `rng` the frame's noise.
    pub fn apply(&self, depth: &mut [f32], w: usize, h: usize, fx: f64, camera_seed: u64, rng: &mut Rng) {
        if depth.len() != w * h || w == 0 || h == 0 {
            return;
        }
        let frame_seed = rng.next_u64();
        self.lose_thin(depth, w, h);
        let sharp = depth.to_vec();
        self.fatten(depth, w, h, frame_seed);
        self.blend(depth, &sharp, w, h, fx, frame_seed);
        self.occlusion_holes(depth, w, h, fx);
        self.patch_holes(depth, w, h, camera_seed, frame_seed);
        self.noise(depth, w, h, fx, frame_seed);
    }

    /// Effect 1, along rows and along columns: a run of pixels nearer than
    /// both its ends by more than [`JUMP`] and shorter than `min_width`
    /// takes the nearer of the two ends' depths.
    fn lose_thin(&self, depth: &mut [f32], w: usize, h: usize) {
        let n = self.min_width;
        if n < 2 {
            return;
        }
        let mut rows = depth.to_vec();
        rows.par_chunks_mut(w).for_each(|row| fill_thin_runs(row, n));
        let mut out = rows.clone();
        // Columns, on the rows' result, one column at a time.
        let mut col = vec![0.0f32; h];
        for u in 0..w {
            for v in 0..h {
                col[v] = rows[v * w + u];
            }
            fill_thin_runs(&mut col, n);
            for v in 0..h {
                out[v * w + u] = col[v];
            }
        }
        depth.copy_from_slice(&out);
    }

    /// Effect 2: each pixel takes the nearest depth within its spread (1 or
    /// up to `edge_spread` pixels, Chebyshev), when that is nearer by more
    /// than [`JUMP`].
    fn fatten(&self, depth: &mut [f32], w: usize, h: usize, frame_seed: u64) {
        if self.edge_spread == 0 {
            return;
        }
        let src = depth.to_vec();
        depth.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            let mut rng = Rng::new(frame_seed ^ 0xFA77_0000 ^ (v as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            for (u, out) in row.iter_mut().enumerate() {
                let r = 1 + rng.below(self.edge_spread) as i64;
                let z = src[v * w + u];
                let mut near = if z > 0.0 { z } else { f32::INFINITY };
                for j in window(u, v, r, w, h) {
                    let d = src[j];
                    if d > 0.0 && d < near {
                        near = d;
                    }
                }
                if near.is_finite() && (z <= 0.0 || near < z - JUMP) {
                    *out = near;
                }
            }
        });
    }

    /// Effect 2b: each pixel's disparity moves toward the mean disparity of
    /// the window's pixels on another surface (more than [`JUMP`] away) by
    /// `edge_blend` × that surface's share of the window × a uniform draw.
    /// The window is read in `sharp`, the depth before the spread: the
    /// matcher sees the true edge, so a near pixel at it is pulled outward
    /// whatever the spread did beside it.
    fn blend(&self, depth: &mut [f32], sharp: &[f32], w: usize, h: usize, fx: f64, frame_seed: u64) {
        if self.edge_blend <= 0.0 || sharp.len() != depth.len() {
            return;
        }
        let fb = fx * self.baseline;
        let r = (self.window / 2).max(1) as i64;
        let src = depth.to_vec();
        depth.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            let mut rng = Rng::new(frame_seed ^ 0xB1E7_0000 ^ (v as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            for (u, out) in row.iter_mut().enumerate() {
                let z = src[v * w + u];
                let draw = rng.uniform();
                if z <= 0.0 {
                    continue;
                }
                let (mut valid, mut other, mut sum) = (0usize, 0usize, 0.0f64);
                for j in window(u, v, r, w, h) {
                    let d = sharp[j];
                    if d <= 0.0 {
                        continue;
                    }
                    valid += 1;
                    if (d - z).abs() > JUMP {
                        other += 1;
                        sum += fb / d as f64;
                    }
                }
                if other == 0 {
                    continue;
                }
                let t = self.edge_blend * other as f64 / valid as f64 * draw;
                let own = fb / z as f64;
                let disparity = own + t.min(1.0) * (sum / other as f64 - own);
                if disparity > 0.0 {
                    *out = (fb / disparity) as f32;
                }
            }
        });
    }

    /// Effect 3a: the right imager sits `baseline` along +x; a pixel that a
    /// nearer one covers in its view has no match.
    fn occlusion_holes(&self, depth: &mut [f32], w: usize, _h: usize, fx: f64) {
        let fb = fx * self.baseline;
        depth.par_chunks_mut(w).for_each(|row| {
            let disparity: Vec<f64> = row
                .iter()
                .map(|&z| if z > 0.0 { fb / z as f64 } else { 0.0 })
                .collect();
            // Scanning right to left, the leftmost column any pixel to the
            // right lands on in the right image.
            let mut leftmost = f64::INFINITY;
            for u in (0..row.len()).rev() {
                if row[u] <= 0.0 {
                    continue;
                }
                let x_right = u as f64 - disparity[u];
                if x_right > leftmost + 0.5 {
                    row[u] = 0.0;
                } else {
                    leftmost = leftmost.min(x_right);
                }
            }
        });
    }

    /// Effect 3b: a smooth random field, fixed per camera, thresholded so
    /// that `holes` of the pixels fall below it; the threshold moves a
    /// little per frame so patch borders flicker.
    fn patch_holes(&self, depth: &mut [f32], w: usize, h: usize, camera_seed: u64, frame_seed: u64) {
        if self.holes <= 0.0 {
            return;
        }
        let field = smooth_field(w, h, 6, camera_seed ^ 0x7E47_0000);
        let mut sorted = field.clone();
        sorted.sort_by(f32::total_cmp);
        let share = self.holes * (1.0 + 0.05 * Rng::new(frame_seed ^ 0x7E47).normal());
        let q = ((share.clamp(0.0, 1.0) * sorted.len() as f64) as usize).min(sorted.len() - 1);
        let threshold = sorted[q];
        for (d, f) in depth.iter_mut().zip(&field) {
            if *f < threshold {
                *d = 0.0;
            }
        }
    }

    /// Effect 4: white disparity noise, box-averaged over the window (so
    /// its σ after averaging is `sigma_px`), turned back into depth.
    fn noise(&self, depth: &mut [f32], w: usize, h: usize, fx: f64, frame_seed: u64) {
        if self.sigma_px <= 0.0 {
            return;
        }
        let k = self.window.max(1);
        let field = smooth_field(w, h, k, frame_seed ^ 0x5E7E_0000);
        let fb = fx * self.baseline;
        for (d, n) in depth.iter_mut().zip(&field) {
            if *d <= 0.0 {
                continue;
            }
            let disparity = fb / *d as f64 + self.sigma_px * *n as f64;
            *d = if disparity > 0.0 {
                (fb / disparity) as f32
            } else {
                0.0
            };
        }
    }
}

/// The pixels of the `(2r + 1)²` window about `(u, v)` that lie in a
/// `w` × `h` image, row by row.
fn window(u: usize, v: usize, r: i64, w: usize, h: usize) -> impl Iterator<Item = usize> {
    (-r..=r).flat_map(move |dv| {
        (-r..=r).filter_map(move |du| {
            let (uu, vv) = (u as i64 + du, v as i64 + dv);
            (uu >= 0 && vv >= 0 && uu < w as i64 && vv < h as i64).then(|| vv as usize * w + uu as usize)
        })
    })
}

/// Along one line of depths: runs nearer than both neighbours by more than
/// [`JUMP`] and shorter than `n` take the nearer neighbour's depth.
fn fill_thin_runs(line: &mut [f32], n: usize) {
    let len = line.len();
    let mut start = 0;
    while start < len {
        let z0 = line[start];
        let mut end = start + 1;
        while end < len && line[end] > 0.0 && z0 > 0.0 && (line[end] - line[end - 1]).abs() <= JUMP {
            end += 1;
        }
        // [start, end) is one surface; its neighbours are start-1 and end.
        if z0 > 0.0 && end - start < n && start > 0 && end < len {
            let (a, b) = (line[start - 1], line[end]);
            let run_max = line[start..end].iter().copied().fold(0.0f32, f32::max);
            if a > run_max + JUMP && b > run_max + JUMP {
                let fill = a.min(b);
                line[start..end].iter_mut().for_each(|z| *z = fill);
            }
        }
        end = end.max(start + 1);
        start = end;
    }
}

/// Unit-variance noise smoothed by a `k` × `k` box: white noise of σ = k,
/// averaged, so the result has σ ≈ 1 and is correlated over `k` pixels.
fn smooth_field(w: usize, h: usize, k: usize, seed: u64) -> Vec<f32> {
    let white: Vec<f32> = (0..h)
        .into_par_iter()
        .flat_map_iter(|v| {
            let mut rng = Rng::new(seed ^ (v as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
            (0..w).map(move |_| rng.normal() as f32).collect::<Vec<_>>()
        })
        .collect();
    let r = (k / 2) as i64;
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, o) in row.iter_mut().enumerate() {
            let mut sum = 0.0f32;
            let mut cnt = 0usize;
            for j in window(u, v, r, w, h) {
                sum += white[j];
                cnt += 1;
            }
            *o = sum / (cnt as f32).sqrt();
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table at 0.6 m with a 2-pixel-wide bar and a 20-pixel square at
    /// 0.5 m.
    fn scene(w: usize, h: usize) -> Vec<f32> {
        let mut d = vec![0.6f32; w * h];
        for v in 10..50 {
            d[v * w + 20] = 0.5;
            d[v * w + 21] = 0.5;
            for u in 40..60 {
                d[v * w + u] = 0.5;
            }
        }
        d
    }

    fn quiet() -> Stereo {
        Stereo {
            sigma_px: 0.0,
            holes: 0.0,
            edge_blend: 0.0,
            ..Default::default()
        }
    }

    #[test]
    fn a_thin_bar_takes_the_background_depth_and_a_wide_face_stays() {
        let (w, h) = (80, 60);
        let mut d = scene(w, h);
        quiet().lose_thin(&mut d, w, h);
        assert_eq!(d[30 * w + 20], 0.6);
        assert_eq!(d[30 * w + 50], 0.5);
    }

    #[test]
    fn the_nearer_surface_spreads_at_most_edge_spread_pixels() {
        let (w, h) = (80, 60);
        let mut d = scene(w, h);
        quiet().fatten(&mut d, w, h, 7);
        // Right of the square (u = 59 is its last column).
        assert_eq!(d[30 * w + 60], 0.5, "one pixel over is always taken");
        assert_eq!(d[30 * w + 62], 0.6, "three pixels over never is");
        let spread = (0..h).filter(|&v| d[v * w + 61] == 0.5).count();
        assert!(spread > 0 && spread < 60, "two pixels over sometimes: {spread}");
    }

    #[test]
    fn a_window_across_an_edge_puts_points_in_the_gap_on_both_sides() {
        let (w, h) = (80, 60);
        let mut d = scene(w, h);
        let sharp = d.clone();
        Stereo {
            edge_blend: 1.0,
            ..quiet()
        }
        .blend(&mut d, &sharp, w, h, 300.0, 7);
        let between = |u: usize| {
            (15..45)
                .filter(|&v| d[v * w + u] > 0.5 && d[v * w + u] < 0.6)
                .count()
        };
        // The square's last column (59, near) and the table beside it (60,
        // far) both move into the gap in most rows; three columns away
        // from the edge the window does not reach it.
        assert!(
            between(59) > 15 && between(60) > 15,
            "{} {}",
            between(59),
            between(60)
        );
        assert_eq!(between(50), 0);
        assert_eq!(between(63), 0);
        // At most by the other surface's share of the window (2 of 5 columns).
        let far = d[30 * w + 60] as f64;
        assert!(300.0 * 0.095 / far < 300.0 * 0.095 / 0.6 + 0.4 * (57.0 - 47.5) + 1e-6);
    }

    #[test]
    fn the_far_side_of_an_edge_loses_a_band_as_wide_as_the_disparity_jump() {
        let (w, h) = (80, 60);
        let mut d = scene(w, h);
        let fx = 300.0;
        quiet().occlusion_holes(&mut d, w, h, fx);
        // Disparity 0.095·300/0.5 = 57 px against 47.5 px: the right
        // imager sees the square 9.5 px further left than the table, so a
        // band that wide left of the square has no match; none right of it.
        let row = &d[30 * w..31 * w];
        let holes: Vec<usize> = (0..w).filter(|&u| row[u] == 0.0).collect();
        // (The bar at u = 20 casts its own band, left of it.)
        assert!(
            holes
                .iter()
                .all(|&u| (30..40).contains(&u) || (10..20).contains(&u)),
            "{holes:?}"
        );
        assert!(holes.iter().filter(|&&u| u >= 30).count() >= 8, "{holes:?}");
        assert!(row[40] > 0.0 && row[60] > 0.0 && row[29] > 0.0);
    }

    #[test]
    fn noise_has_the_disparity_sigma_and_is_correlated() {
        let (w, h) = (200, 200);
        let z = 0.6f32;
        let mut d = vec![z; w * h];
        let s = Stereo {
            holes: 0.0,
            ..Default::default()
        };
        let fx = 300.0;
        s.noise(&mut d, w, h, fx, 3);
        let err: Vec<f64> = d.iter().map(|&x| (x - z) as f64).collect();
        let sd = (err.iter().map(|e| e * e).sum::<f64>() / err.len() as f64).sqrt();
        let want = 0.36 * s.sigma_px / (fx * s.baseline);
        assert!((sd / want - 1.0).abs() < 0.15, "σ {sd} against {want}");
        // Neighbours agree far more than independent pixels would.
        let mut c = 0.0;
        for v in 0..h {
            for u in 0..w - 1 {
                c += err[v * w + u] * err[v * w + u + 1];
            }
        }
        let corr = c / ((h * (w - 1)) as f64) / (sd * sd);
        assert!(corr > 0.6, "neighbour correlation {corr}");
    }

    #[test]
    fn patches_stay_put_between_frames_of_one_camera() {
        let (w, h) = (120, 90);
        let s = Stereo {
            sigma_px: 0.0,
            min_width: 0,
            edge_spread: 0,
            edge_blend: 0.0,
            ..Default::default()
        };
        let holes = |frame: u64| {
            let mut d = vec![0.6f32; w * h];
            s.apply(&mut d, w, h, 300.0, 42, &mut Rng::new(frame));
            d.iter().map(|&x| x == 0.0).collect::<Vec<_>>()
        };
        let (a, b) = (holes(1), holes(2));
        let na = a.iter().filter(|&&x| x).count();
        assert!(na > w * h / 100 && na < w * h / 10, "{na} holes");
        let both = a.iter().zip(&b).filter(|(x, y)| **x && **y).count();
        assert!(both * 10 > na * 7, "{both} of {na} holes in both frames");
    }
}
