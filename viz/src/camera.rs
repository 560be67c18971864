//! What each camera saw: a pinhole under its recorded pose with the
//! colour, depth and instance-mask images the front end used, and the
//! labelled points the front end removed, so that a failure of
//! segmentation, of the front end or of registration can be told apart.

use std::collections::BTreeMap;

use mp_library::Pose;
use rerun::RecordingStream;

use crate::episode::transform;
use crate::sink::VizError;

/// One camera's frame at an observation.
pub struct CameraView<'a> {
    pub name: &'a str,
    pub width: usize,
    pub height: usize,
    /// fx, fy, cx, cy.
    pub k: [f64; 4],
    /// World from the optical frame (x right, y down, z forward).
    pub pose: Pose,
    pub rgb: Option<&'a [[u8; 3]]>,
    /// Metres; 0 = no reading.
    pub depth: &'a [f32],
    /// Instance id per pixel; 0 = background.
    pub ids: &'a [u32],
    /// World points of labelled pixels the front end removed.
    pub removed: &'a [[f32; 3]],
}

/// Removed points: red, so they stand out against the parts' colours.
const REMOVED: [u8; 3] = [230, 40, 40];

fn rerr(what: &str) -> impl FnOnce(rerun::RecordingStreamError) -> VizError + '_ {
    move |source| VizError::Rerun {
        what: what.to_owned(),
        source,
    }
}

/// A colour per instance id that stays the same across recordings.
pub(crate) fn label_color(id: u32) -> rerun::Rgba32 {
    let h = id.wrapping_mul(2_654_435_761);
    let c = |s: u32| 60 + ((h >> s) & 0xff) as u8 % 180;
    rerun::Rgba32::from_rgb(c(0), c(8), c(16))
}

/// Names the mask's instance ids (where they fit a class id, u16) for
/// every image below `path`.
pub fn log_labels(rec: &RecordingStream, path: &str, labels: &BTreeMap<u32, String>) -> Result<(), VizError> {
    // Background (id 0) stays clear, so the mask tints only the parts.
    let mut infos: Vec<(u16, &str, rerun::Rgba32)> =
        vec![(0, "background", rerun::Rgba32::from_unmultiplied_rgba(0, 0, 0, 0))];
    infos.extend(
        labels
            .iter()
            .filter(|(id, _)| **id != 0)
            .filter_map(|(&id, name)| Some((u16::try_from(id).ok()?, name.as_str(), label_color(id)))),
    );
    rec.log(path, &rerun::AnnotationContext::new(infos))
        .map_err(rerr(path))
}

/// Logs every camera under `base/<camera>` (transform, pinhole at
/// `image`, and `image/rgb`, `image/depth`, `image/mask`), and each
/// camera's removed points at `removed/<camera>`.
pub fn log_cameras(
    rec: &RecordingStream,
    base: &str,
    removed: &str,
    cams: &[CameraView],
) -> Result<(), VizError> {
    for c in cams {
        let at = format!("{base}/{}", crate::library::slug(c.name));
        rec.log(at.as_str(), &transform(&c.pose)).map_err(rerr(&at))?;
        let image = format!("{at}/image");
        let [fx, fy, cx, cy] = c.k;
        let projection = rerun::components::PinholeProjection::from_focal_length_and_principal_point(
            [fx as f32, fy as f32],
            [cx as f32, cy as f32],
        );
        rec.log(
            image.as_str(),
            &rerun::Pinhole::new(projection)
                .with_resolution([c.width as f32, c.height as f32])
                .with_image_plane_distance(0.05),
        )
        .map_err(rerr(&image))?;
        let size = [c.width as u32, c.height as u32];
        let n = c.width * c.height;
        let rgb_path = format!("{image}/rgb");
        match c.rgb.filter(|p| p.len() == n) {
            Some(px) => {
                let bytes: Vec<u8> = px.iter().flatten().copied().collect();
                rec.log(rgb_path.as_str(), &rerun::Image::from_rgb24(bytes, size))
            }
            None => rec.log(rgb_path.as_str(), &rerun::Clear::flat()),
        }
        .map_err(rerr(&rgb_path))?;
        let depth_path = format!("{image}/depth");
        if c.depth.len() == n {
            let bytes: Vec<u8> = c.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
            rec.log(
                depth_path.as_str(),
                &rerun::DepthImage::from_data_type_and_bytes(bytes, size, rerun::ChannelDatatype::F32)
                    .with_meter(1.0),
            )
            .map_err(rerr(&depth_path))?;
        }
        let mask_path = format!("{image}/mask");
        if c.ids.len() == n {
            let bytes: Vec<u8> = c
                .ids
                .iter()
                .flat_map(|&i| u16::try_from(i).unwrap_or(u16::MAX).to_le_bytes())
                .collect();
            let format = rerun::components::ImageFormat::segmentation(size, rerun::ChannelDatatype::U16);
            rec.log(mask_path.as_str(), &rerun::SegmentationImage::new(bytes, format))
                .map_err(rerr(&mask_path))?;
        }
        let gone = format!("{removed}/{}", crate::library::slug(c.name));
        rec.log(
            gone.as_str(),
            &rerun::Points3D::new(c.removed.iter().copied())
                .with_radii([0.002])
                .with_colors([rerun::Color::from_rgb(REMOVED[0], REMOVED[1], REMOVED[2])]),
        )
        .map_err(rerr(&gone))?;
    }
    Ok(())
}
