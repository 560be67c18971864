//! A demo library as a recording: every sample's `P_ab` (parts a and b
//! tinted apart) under `world/<task>/<key>`, one demo per tick of the
//! `sample` timeline, so that a key's demos can be stepped through.

use mp_library::DemoSample;
use rerun::RecordingStream;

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

pub fn log_library(rec: &RecordingStream, samples: &[DemoSample]) -> Result<(), VizError> {
    let mut per_key: std::collections::BTreeMap<(String, String), i64> = Default::default();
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
        let line = format!(
            "{} | {} | demo {} step {} ({}): a {} points, b {} points, source {}",
            s.task,
            s.key,
            s.episode,
            s.step,
            s.phase,
            s.part_a.len(),
            s.part_b.len(),
            s.source
        );
        rec.log("log", &rerun::TextLog::new(line))
            .map_err(err("log".into()))?;
    }
    Ok(())
}
