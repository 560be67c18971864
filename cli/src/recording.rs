//! The reader's camera frames as `mp-viz` draws them: a borrow, so a
//! recording of a batch copies no image.

use mp_ingest::clouds::CameraFrame;
use mp_viz::CameraView;

pub fn camera_views(frames: &[CameraFrame]) -> Vec<CameraView<'_>> {
    frames
        .iter()
        .map(|f| CameraView {
            name: &f.camera,
            width: f.width,
            height: f.height,
            k: f.k,
            pose: f.pose,
            rgb: f.rgb.as_deref(),
            depth: &f.depth,
            ids: &f.ids,
            removed: &f.removed,
        })
        .collect()
}
