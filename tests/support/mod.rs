//! Helpers the cross-crate tests share.

// Each test crate compiles this module and uses some of it.
#![allow(dead_code)]

use std::path::PathBuf;

use mp_ingest::{Profile, Session};
use mp_library::DemoSample;

/// What mp-ingest would add to a library for these recordings.
pub fn demo_samples(logs: &[PathBuf]) -> Vec<DemoSample> {
    demo_samples_with(logs, &Profile::default())
}

/// The same under `profile` (a segmentation asked for, say).
pub fn demo_samples_with(logs: &[PathBuf], profile: &Profile) -> Vec<DemoSample> {
    logs.iter()
        .flat_map(|p| {
            let s = Session::open(p, profile).unwrap();
            let name = p.display().to_string();
            mp_ingest::demos::demonstration(&s, profile, None, &name, &name, 0)
                .unwrap()
                .samples
        })
        .collect()
}

/// Another simulator's recordings (`../shared/policy-dev`) read through
/// their front camera alone.
pub fn front_camera_only() -> Profile {
    let front = mp_ingest::profile::CameraTopics {
        color: "/front/color/image_raw".into(),
        depth: "/front/aligned_depth_to_color/image_raw".into(),
        info: "/front/color/camera_info".into(),
        mask: Some("/front/mask".into()),
        depth_info: None,
    };
    Profile {
        cameras: Some([("front".to_string(), front)].into()),
        ..Profile::default()
    }
}
