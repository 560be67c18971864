//! Depth recorded in the depth camera's own frame, registered to the
//! colour camera's pixels: what realsense-ros's `align_depth` does on the
//! robot, done here for recordings made without it (`depth/image_rect_raw`
//! beside `depth/camera_info`). Each reading is carried into the colour
//! camera and drawn over the colour pixels its own pixel covers there,
//! the nearest surface winning where two land on one pixel.

use mp_library::Pose;
use nalgebra::Point3;

use crate::images::{LIMITS, Raster};
use crate::messages::CameraInfo;

/// `depth` (metres, 0 for none, in the camera `from`) as the colour camera
/// `to` would see it: its size, its pixels. `colour_to_depth` is the depth
/// camera's pose in the colour camera's frame.
pub fn to_colour(
    depth: &Raster<f32>,
    from: &CameraInfo,
    to: &CameraInfo,
    colour_to_depth: &Pose,
) -> Result<Raster<f32>, String> {
    let (w, h) = (to.width as usize, to.height as usize);
    if w == 0
        || h == 0
        || w as u64 * h as u64 > LIMITS.1 / 4
        || w > LIMITS.0 as usize
        || h > LIMITS.0 as usize
    {
        return Err(format!(
            "colour CameraInfo size {w}x{h} cannot take registered depth"
        ));
    }
    let (fx, fy, cx, cy) = (from.k[0], from.k[4], from.k[2], from.k[5]);
    let (gx, gy, gu, gv) = (to.k[0], to.k[4], to.k[2], to.k[5]);
    if !(fx > 0.0 && fy > 0.0 && gx > 0.0 && gy > 0.0) || [cx, cy, gu, gv].iter().any(|v| !v.is_finite()) {
        return Err("a depth or colour CameraInfo has no usable focal length".to_owned());
    }
    // A depth pixel covers about this many colour pixels across.
    let reach = ((gx / fx).max(gy / fy).ceil() as usize).clamp(1, 8);
    let mut out = vec![f32::INFINITY; w * h];
    for v in 0..depth.height {
        for u in 0..depth.width {
            let z = depth.pixels[v * depth.width + u] as f64;
            if z <= 0.0 {
                continue;
            }
            let p = colour_to_depth * Point3::new((u as f64 - cx) / fx * z, (v as f64 - cy) / fy * z, z);
            if p.z <= 0.0 {
                continue;
            }
            // The colour pixels this depth pixel's square covers (its
            // corners' projections, at the reading's depth).
            let (u0, v0) = (
                gx * (p.x - 0.5 * z / fx) / p.z + gu,
                gy * (p.y - 0.5 * z / fy) / p.z + gv,
            );
            let (u1, v1) = (
                gx * (p.x + 0.5 * z / fx) / p.z + gu,
                gy * (p.y + 0.5 * z / fy) / p.z + gv,
            );
            let lo = |a: f64| (a + 0.5).floor();
            let (ua, ub) = (
                lo(u0.min(u1)),
                lo(u0.max(u1)).min(lo(u0.min(u1)) + reach as f64 - 1.0),
            );
            let (va, vb) = (
                lo(v0.min(v1)),
                lo(v0.max(v1)).min(lo(v0.min(v1)) + reach as f64 - 1.0),
            );
            if ub < 0.0 || vb < 0.0 || ua >= w as f64 || va >= h as f64 {
                continue;
            }
            let zc = p.z as f32;
            for y in va.max(0.0) as usize..=(vb as usize).min(h - 1) {
                for x in ua.max(0.0) as usize..=(ub as usize).min(w - 1) {
                    let d = &mut out[y * w + x];
                    if zc < *d {
                        *d = zc;
                    }
                }
            }
        }
    }
    for d in &mut out {
        if !d.is_finite() {
            *d = 0.0;
        }
    }
    Ok(Raster {
        width: w,
        height: h,
        pixels: out,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn info(w: u32, h: u32, f: f64) -> CameraInfo {
        CameraInfo {
            stamp: 0,
            frame_id: String::new(),
            width: w,
            height: h,
            k: [
                f,
                0.0,
                w as f64 / 2.0 - 0.5,
                0.0,
                f,
                h as f64 / 2.0 - 0.5,
                0.0,
                0.0,
                1.0,
            ],
        }
    }

    /// A wall 1 m away with a box 20 cm nearer, seen by a depth camera
    /// 15 mm beside the colour camera at half its resolution: registered,
    /// every colour pixel reads the surface the colour camera sees there
    /// (the box's edge where the colour camera puts it, not where the
    /// depth camera does), and the wall is whole.
    #[test]
    fn a_box_before_a_wall_lands_where_the_colour_camera_sees_it() {
        let (dw, dh) = (80usize, 60usize);
        let di = info(dw as u32, dh as u32, 60.0);
        let ci = info(160, 120, 120.0);
        let baseline = 0.015;
        // The box: x in [-0.1, 0.1] at z = 0.8 in the colour camera's frame.
        let mut px = vec![0.0f32; dw * dh];
        for v in 0..dh {
            for u in 0..dw {
                // Depth camera at x = -baseline in the colour frame.
                let rx = (u as f64 - (dw as f64 / 2.0 - 0.5)) / 60.0;
                // Where the ray meets the box plane (z 0.8), in colour x.
                let xb = rx * 0.8 - baseline;
                px[v * dw + u] = if xb.abs() <= 0.1 { 0.8 } else { 1.0 };
            }
        }
        let depth = Raster {
            width: dw,
            height: dh,
            pixels: px,
        };
        let pose = Pose::from_parts(Translation3::new(-baseline, 0.0, 0.0), UnitQuaternion::identity());
        let r = to_colour(&depth, &di, &ci, &pose).expect("registered");
        assert_eq!((r.width, r.height), (160, 120));
        let row = 60;
        for u in 2..158 {
            // Where the colour camera's ray meets the box's plane; a
            // pixel within one depth pixel of the box's edge may be
            // either surface.
            let x = (u as f64 - 79.5) / 120.0 * 0.8;
            let want = if x.abs() <= 0.1 - 0.015 {
                0.8
            } else if x.abs() >= 0.1 + 0.015 {
                1.0
            } else {
                continue;
            };
            let got = r.pixels[row * 160 + u] as f64;
            // The wall just past the box's edge on the depth camera's far
            // side is in its shadow: no reading there is right too.
            if got == 0.0 && want == 1.0 && x > 0.0 && x < 0.1 + 0.03 {
                continue;
            }
            assert!((got - want).abs() < 1e-6, "u {u}: {got} against {want}");
        }
        let readings = r.pixels.iter().filter(|&&z| z > 0.0).count();
        assert!(
            readings as f64 > 0.9 * (160.0 * 120.0),
            "{readings} of {}",
            160 * 120
        );
    }
}
