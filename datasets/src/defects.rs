//! What a real rig gets wrong, reproduced on demand: extrinsics that are a
//! few millimetres and tenths of a degree off, instance masks that spill
//! over object boundaries, and depth that mixes foreground and background
//! at silhouettes ("flying pixels"). The ground truth is never touched:
//! these change only what is recorded, so a policy is scored against where
//! things really were.
//!
//! Every defect draws from its own seeded stream, so turning one on does
//! not move anything else in a session (same scene, same expert, same
//! depth noise elsewhere).

use mp_library::Pose;
use nalgebra::{Translation3, Unit, UnitQuaternion};
use rayon::prelude::*;

use crate::Rng;

/// The defects a session is recorded with; the default is a perfect rig.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Defects {
    /// Extrinsic error per camera: translation (metres) and rotation
    /// (degrees), each in a random direction, drawn anew per episode.
    pub calib_error: Option<(f64, f64)>,
    /// Mask spill radius in pixels (0: exact masks).
    pub mask_bleed: f64,
    /// Depth at silhouettes mixes the two surfaces instead of dropping out.
    pub flying_pixels: bool,
    /// Active stereo depth instead of the time-of-flight noise model.
    pub stereo: Option<crate::stereo::Stereo>,
    /// Exposure and white balance per camera and episode, up to this share
    /// off (0: every camera sees the scene's true colours).
    pub lighting: f64,
    /// The scene's exposure, one gain for all its cameras, up to this
    /// share off per episode (0: as the scene is lit for every episode).
    pub scene_exposure: f64,
}

impl Defects {
    pub fn is_clean(&self) -> bool {
        *self == Self::default()
    }

    /// Parses `MM,DEG` as given to `--calib-error`.
    pub fn parse_calib(s: &str) -> Result<(f64, f64), String> {
        let (mm, deg) = s
            .split_once(',')
            .ok_or_else(|| format!("--calib-error wants MM,DEG (e.g. 2,0.3), got '{s}'"))?;
        let num = |x: &str| {
            x.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && (0.0..=100.0).contains(v))
                .ok_or_else(|| format!("--calib-error: '{x}' is not a number between 0 and 100"))
        };
        Ok((num(mm)? / 1000.0, num(deg)?))
    }
}

/// A camera pose as a miscalibrated rig records it: moved by exactly
/// `metres` and turned by exactly `degrees`, about random directions.
pub fn miscalibrate(pose: &Pose, metres: f64, degrees: f64, rng: &mut Rng) -> Pose {
    let shift = rng.direction() * metres;
    let axis = Unit::new_normalize(rng.direction());
    let turn = UnitQuaternion::from_axis_angle(&axis, degrees.to_radians());
    // The error is in the camera's own frame, as a hand-eye or extrinsic
    // calibration error is: it turns the camera about its optical centre.
    *pose * Pose::from_parts(Translation3::from(shift), turn)
}

/// One camera's exposure and white balance in one episode: per channel,
/// the gain its colours are recorded with. Auto exposure and auto white
/// balance settle differently per camera and per scene, so a demo's part
/// and the same part in a test (or in the camera beside) differ in colour
/// by a common gain, up to `share` off in exposure and a third of that per
/// channel, with bright surfaces clipped.
pub fn camera_gains(share: f64, rng: &mut Rng) -> [f64; 3] {
    let exposure = rng.range(-share, share).exp();
    let balance = share / 3.0;
    [0, 1, 2].map(|_| exposure * rng.range(-balance, balance).exp())
}

/// One episode's exposure, common to all its cameras: a room lit anew
/// between the demos and a test (the day's light, the lamps), or a rig
/// whose auto exposure follows the scene; a gain up to `share` off
/// (e^±share), which no balancing of the cameras against each other sees.
pub fn scene_gain(share: f64, rng: &mut Rng) -> f64 {
    rng.range(-share, share).exp()
}

/// `color` as recorded by a camera of these gains.
pub fn expose(color: &mut [[u8; 3]], gains: [f64; 3]) {
    for px in color {
        for (c, g) in px.iter_mut().zip(gains) {
            *c = (*c as f64 * g).round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Instance labels spilled across boundaries, as a learned segmenter does:
/// a pixel within `radius` pixels of another instance may take that
/// instance's id (the nearer, the likelier), whether it was background or
/// a neighbouring object. Rows draw from their own streams of `rng`'s seed.
pub fn bleed_mask(mask: &[u16], w: usize, h: usize, radius: f64, rng: &mut Rng) -> Vec<u16> {
    if radius <= 0.0 || mask.len() != w * h {
        return mask.to_vec();
    }
    let r = radius.ceil() as i64;
    let frame_seed = rng.next_u64();
    let mut out = mask.to_vec();
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let mut rng = Rng::new(frame_seed ^ (v as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
        for (u, px) in row.iter_mut().enumerate() {
            let own = mask[v * w + u];
            let mut nearest: Option<(f64, u16)> = None;
            for dv in -r..=r {
                for du in -r..=r {
                    let (uu, vv) = (u as i64 + du, v as i64 + dv);
                    if uu < 0 || vv < 0 || uu >= w as i64 || vv >= h as i64 {
                        continue;
                    }
                    let id = mask[vv as usize * w + uu as usize];
                    let d = ((du * du + dv * dv) as f64).sqrt();
                    if id == 0 || id == own || d > radius + 0.5 {
                        continue;
                    }
                    if nearest.is_none_or(|(best, _)| d < best) {
                        nearest = Some((d, id));
                    }
                }
            }
            if let Some((d, id)) = nearest {
                let p = 0.9 * (radius + 0.5 - d).clamp(0.0, 1.0);
                if rng.uniform() < p {
                    *px = id;
                }
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn miscalibration_has_the_asked_size() {
        let mut rng = Rng::new(3);
        let p = Pose::from_parts(Translation3::new(0.5, 0.2, 0.6), rng.rotation());
        let q = miscalibrate(&p, 0.002, 0.3, &mut rng);
        let d = p.inverse() * q;
        assert!((d.translation.vector.norm() - 0.002).abs() < 1e-12);
        assert!((d.rotation.angle().to_degrees() - 0.3).abs() < 1e-9);
    }

    #[test]
    fn a_cameras_gains_stay_within_the_asked_share_and_clip() {
        let mut rng = Rng::new(5);
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for _ in 0..200 {
            let g = camera_gains(0.3, &mut rng);
            for k in g {
                lo = lo.min(k);
                hi = hi.max(k);
            }
            // The channels share the exposure; white balance parts them
            // by at most 2 × 0.1 in log gain.
            let spread = g.iter().map(|k| k.ln()).fold(f64::MIN, f64::max)
                - g.iter().map(|k| k.ln()).fold(f64::MAX, f64::min);
            assert!(spread <= 0.2 + 1e-12, "white balance {spread}");
        }
        assert!(
            lo >= (-0.4f64).exp() - 1e-12 && hi <= 0.4f64.exp() + 1e-12,
            "{lo}..{hi}"
        );
        assert!(lo < 0.8 && hi > 1.25, "the draws cover the range: {lo}..{hi}");
        let mut px = [[200u8, 100, 0], [10, 20, 30]];
        expose(&mut px, [1.5, 0.5, 2.0]);
        assert_eq!(px, [[255, 50, 0], [15, 10, 60]]);
        assert_eq!(camera_gains(0.0, &mut rng), [1.0; 3]);
    }

    #[test]
    fn bleeding_spills_only_near_boundaries() {
        // A 6x6 square of id 7 in a 20x20 background.
        let (w, h) = (20, 20);
        let mut mask = vec![0u16; w * h];
        for v in 7..13 {
            for u in 7..13 {
                mask[v * w + u] = 7;
            }
        }
        let out = bleed_mask(&mask, w, h, 1.5, &mut Rng::new(1));
        let grown = (0..w * h).filter(|&i| mask[i] == 0 && out[i] == 7).count();
        assert!(grown > 10, "the square grows onto the background ({grown} px)");
        for v in 0..h {
            for u in 0..w {
                let far = !(5..15).contains(&u) || !(5..15).contains(&v);
                if far {
                    assert_eq!(out[v * w + u], 0, "spill 3 px away at ({u}, {v})");
                }
            }
        }
        // The square's own interior is not touched (no other id near it).
        assert!((8..12).all(|v| (8..12).all(|u| out[v * w + u] == 7)));
        assert_eq!(bleed_mask(&mask, w, h, 0.0, &mut Rng::new(1)), mask);
    }

    #[test]
    fn calib_error_parses_millimetres_and_degrees() {
        assert_eq!(Defects::parse_calib("2,0.3"), Ok((0.002, 0.3)));
        assert!(Defects::parse_calib("2").is_err());
        assert!(Defects::parse_calib("x,1").is_err());
        assert!(Defects::parse_calib("nan,1").is_err());
    }
}
