//! A demo library as a recording: every sample's `P_ab` (parts a and b
//! tinted apart) under `world/<task>/<key>`, one demo per tick of the
//! `sample` timeline, so that a key's demos can be stepped through; and,
//! where the recording a demo came from is at hand, the camera frames its
//! clouds were cut from, under `cameras/<task>/step<k>/<camera>`.

use std::collections::BTreeSet;

use mp_library::DemoSample;
use rerun::RecordingStream;

use crate::camera::{CameraView, log_cameras, log_labels};
use crate::episode::{points, transform};
use crate::sink::VizError;
use crate::{PART_A, PART_B};

/// Entity-path-safe form of a task or key ("pick up the mug" → "pick_up_the_mug").
pub fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The camera frames of one demo step, or why there are none.
pub struct SourceFrames<'a> {
    /// The recording, as the library names it (`DemoSample::source`).
    pub source: &'a str,
    pub step: u32,
    pub cameras: Result<Vec<CameraView<'a>>, String>,
    /// The recording's instance ids and names (the masks' legend).
    pub labels: Option<&'a std::collections::BTreeMap<u32, String>>,
}

/// Logs every sample, and each demo step's frames once, with its first
/// sample. Returns the camera views a blueprint should show: (name, image
/// entity).
pub fn log_library(
    rec: &RecordingStream,
    samples: &[DemoSample],
    frames: &[SourceFrames],
) -> Result<Vec<(String, String)>, VizError> {
    let mut per_key: std::collections::BTreeMap<(String, String), i64> = Default::default();
    let mut shown: BTreeSet<(String, u32)> = BTreeSet::new();
    let mut views: BTreeSet<(String, String)> = BTreeSet::new();
    for s in samples {
        let n = per_key.entry((s.task.clone(), s.key.clone())).or_default();
        rec.set_time_sequence("sample", *n);
        *n += 1;
        let base = format!("world/{}/{}", slug(&s.task), slug(&s.key));
        let err = |what: String| move |source| VizError::Rerun { what, source };
        let a = format!("{base}/part_a");
        let b = format!("{base}/part_b");
        rec.log(a.as_str(), &points(&s.part_a.transformed(&s.t_a), Some(PART_A)))
            .map_err(err(a.clone()))?;
        rec.log(b.as_str(), &points(&s.part_b.transformed(&s.t_b), Some(PART_B)))
            .map_err(err(b.clone()))?;
        if s.phase == mp_library::Phase::Pick {
            let g = format!("{base}/tcp");
            rec.log(g.as_str(), &transform(&s.t_a)).map_err(err(g.clone()))?;
            rec.log(g.as_str(), &rerun::TransformAxes3D::new(0.05))
                .map_err(err(g.clone()))?;
        }
        if shown.insert((s.source.clone(), s.step)) {
            let cams = format!("cameras/{}/step{}", slug(&s.task), s.step);
            match frames.iter().find(|f| f.source == s.source && f.step == s.step) {
                Some(SourceFrames {
                    cameras: Ok(c),
                    labels,
                    ..
                }) => {
                    if let Some(l) = labels {
                        log_labels(rec, &cams, l)?;
                    }
                    let removed = format!("{cams}/removed");
                    log_cameras(rec, &cams, &removed, c)?;
                    for v in c {
                        let cam = slug(v.name);
                        views.insert((
                            format!("step {} {}", s.step, v.name),
                            format!("{cams}/{cam}/image"),
                        ));
                    }
                }
                Some(SourceFrames {
                    cameras: Err(why), ..
                }) => {
                    rec.log(cams.as_str(), &rerun::Clear::recursive())
                        .map_err(err(cams.clone()))?;
                    let line = format!("demo {} step {}: no camera frames: {why}", s.episode, s.step);
                    rec.log("log", &rerun::TextLog::new(line).with_level("WARN"))
                        .map_err(err("log".into()))?;
                }
                None => {}
            }
        }
        let line = format!(
            "{} | {} | demo {} step {} ({}): a {} points, b {} points",
            s.task,
            s.key,
            s.episode,
            s.step,
            s.phase,
            s.part_a.len(),
            s.part_b.len(),
        );
        rec.log("log", &rerun::TextLog::new(line))
            .map_err(err("log".into()))?;
    }
    Ok(views.into_iter().collect())
}
