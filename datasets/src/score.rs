//! Judging predictions against the ground-truth sidecars, symmetry-aware.
//!
//! A prediction is right when some pose the truth allows lies within the
//! tolerances. For an object symmetric about its own z axis (a paper roll),
//! a TCP pose turned about that axis (through the object, where the object
//! is at that keyframe) is as right as the expert's: the grasp or the
//! placement it gives is the same up to the symmetry.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mp_library::Phase;
use mp_library::Pose;
use mp_library::pose::{from_row_major, pose_error};
use mp_library::predictions::PredictionRecord;
use nalgebra::{Unit, UnitQuaternion, Vector3};

use crate::tasks::Symmetry;
use crate::truth::{Truth, pose};

#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error("{path}: {message}")]
    Sidecar { path: PathBuf, message: String },
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error("{path}:{line}: expected episode,step,phase,m00..m33")]
    Csv { path: PathBuf, line: usize },
    #[error(transparent)]
    Predictions(#[from] mp_library::store::StoreError),
}

/// Per phase of a step: (TCP pose, object pose) at that keyframe, world frame.
pub type StepTruth = BTreeMap<String, (Pose, Pose)>;

/// The truth of one episode, read from its sidecar.
#[derive(Clone, Debug)]
pub struct EpisodeTruth {
    pub task: String,
    pub symmetry: Symmetry,
    /// Per step: the object and its keyframes.
    pub steps: Vec<(String, StepTruth)>,
}

/// The sidecar beside a recording: `name.json` for `name.mcap` or for a
/// rosbag2 directory `name/`.
pub fn sidecar_path(recording: &Path) -> PathBuf {
    recording.with_extension("json")
}

/// Reads a sidecar; object poses at each keyframe follow from the initial
/// poses and the rigid carry from pick to each later keyframe.
pub fn read_truth(path: &Path) -> Result<EpisodeTruth, ScoreError> {
    let bad = |message: String| ScoreError::Sidecar {
        path: path.to_owned(),
        message,
    };
    let truth = Truth::read(path).map_err(bad)?;
    let mut poses: BTreeMap<String, Pose> = BTreeMap::new();
    for (name, m) in &truth.initial_poses_world {
        poses.insert(
            name.clone(),
            pose(m).ok_or_else(|| bad(format!("pose of {name}")))?,
        );
    }
    let mut steps = Vec::new();
    for s in &truth.steps {
        let object = s.object.clone();
        let start = *poses
            .get(&object)
            .ok_or_else(|| bad(format!("no initial pose of {object}")))?;
        let tcp = |phase: Phase| s.keyframes.get(phase.name()).and_then(|k| pose(&k.tcp_world));
        let pick = tcp(Phase::Pick).ok_or_else(|| bad(format!("step of {object}: no pick keyframe")))?;
        let mut phases = BTreeMap::new();
        for phase in Phase::ALL {
            let Some(t) = tcp(phase) else { continue };
            phases.insert(phase.name().to_owned(), (t, t * pick.inverse() * start));
        }
        if let Some((_, after)) = phases.get(Phase::Place.name()) {
            poses.insert(object.clone(), *after);
        }
        steps.push((object, phases));
    }
    Ok(EpisodeTruth {
        task: truth.task,
        symmetry: truth.symmetry,
        steps,
    })
}

/// Error (metres, degrees) of `predicted` against the truth, the best over
/// the poses the object's symmetry allows. `object` is the object's pose at
/// that keyframe (its z axis is the symmetry axis).
pub fn symmetric_error(
    truth: &Pose,
    object: &Pose,
    predicted: &Pose,
    symmetry: Symmetry,
    tolerance: (f64, f64),
) -> (f64, f64) {
    match symmetry {
        Symmetry::None => pose_error(truth, predicted),
        Symmetry::AxialZ | Symmetry::QuarterTurnZ | Symmetry::HalfTurnZ => {
            let axis = Unit::new_normalize(object.rotation * Vector3::z());
            let centre = object.translation.vector;
            let worst = |e: (f64, f64)| (e.0 / tolerance.0).max(e.1 / tolerance.1);
            let turned = |deg: f64| {
                let q = UnitQuaternion::from_axis_angle(&axis, deg.to_radians());
                let mut p = *truth;
                p.rotation = q * truth.rotation;
                p.translation.vector = q * (truth.translation.vector - centre) + centre;
                pose_error(&p, predicted)
            };
            let best = |angles: &mut dyn Iterator<Item = f64>| {
                angles
                    .map(turned)
                    .min_by(|a, b| worst(*a).total_cmp(&worst(*b)))
                    .unwrap_or_else(|| pose_error(truth, predicted))
            };
            if symmetry == Symmetry::QuarterTurnZ {
                return best(&mut [0.0, 90.0, 180.0, 270.0].into_iter());
            }
            if symmetry == Symmetry::HalfTurnZ {
                return best(&mut [0.0, 180.0].into_iter());
            }
            // A coarse sweep, then a fine one about the best coarse angle.
            let coarse = (0..360)
                .map(|d| d as f64)
                .min_by(|a, b| worst(turned(*a)).total_cmp(&worst(turned(*b))));
            let c = coarse.unwrap_or(0.0);
            (-20..=20)
                .map(|k| turned(c + k as f64 * 0.05))
                .min_by(|a, b| worst(*a).total_cmp(&worst(*b)))
                .unwrap_or_else(|| pose_error(truth, predicted))
        }
    }
}

/// One scored (episode, step, phase).
#[derive(Clone, Debug)]
pub struct Scored {
    pub episode: String,
    pub task: String,
    pub step: u32,
    pub phase: String,
    /// `None` when there was no prediction (a refusal or a missing row).
    pub error: Option<(f64, f64)>,
    pub success: bool,
}

/// Scores every truth keyframe of every episode named in `predictions`;
/// a keyframe without a predicted pose counts as a failure. `tolerance`
/// (metres, degrees) is one for all, or `None` for each task's own (see
/// `Task::tolerance`; 1 cm / 10° for a task this build does not know).
pub fn score(
    predictions: &[PredictionRecord],
    tolerance: Option<(f64, f64)>,
) -> Result<Vec<Scored>, ScoreError> {
    let mut episodes: Vec<&str> = predictions.iter().map(|p| p.episode.as_str()).collect();
    episodes.sort();
    episodes.dedup();
    let mut out = Vec::new();
    for ep in episodes {
        let truth = read_truth(&sidecar_path(Path::new(ep)))?;
        let tolerance = tolerance.unwrap_or_else(|| task_tolerance(&truth.task));
        for (i, (_, phases)) in truth.steps.iter().enumerate() {
            let step = i as u32 + 1;
            for (phase, (tcp, object)) in phases {
                let predicted = predictions
                    .iter()
                    .find(|p| p.episode == ep && p.step == step && p.phase.name() == phase)
                    .and_then(|p| p.tcp);
                let error = predicted.map(|p| symmetric_error(tcp, object, &p, truth.symmetry, tolerance));
                out.push(Scored {
                    episode: ep.to_owned(),
                    task: truth.task.clone(),
                    step,
                    phase: phase.clone(),
                    error,
                    success: error.is_some_and(|(t, r)| t <= tolerance.0 && r <= tolerance.1),
                });
            }
        }
    }
    Ok(out)
}

/// A task's own success tolerance (metres, degrees), from its clearance.
pub fn task_tolerance(task: &str) -> (f64, f64) {
    crate::tasks::task(task).map_or((0.01, 10.0), |t| t.tolerance)
}

/// Reads predictions from `mp-infer --out` Parquet or `--csv` CSV.
pub fn read_predictions(path: &Path) -> Result<Vec<PredictionRecord>, ScoreError> {
    if path.extension().is_some_and(|e| e == "csv") {
        let text = std::fs::read_to_string(path).map_err(|source| {
            ScoreError::Io(mp_library::IoError {
                path: path.to_owned(),
                source,
            })
        })?;
        let mut out = Vec::new();
        for (n, line) in text.lines().enumerate().skip(1) {
            let f: Vec<&str> = line.split(',').collect();
            let bad = || ScoreError::Csv {
                path: path.to_owned(),
                line: n + 1,
            };
            if f.len() != 19 {
                return Err(bad());
            }
            let mut m = [0.0; 16];
            for (k, v) in f[3..].iter().enumerate() {
                m[k] = v.parse().map_err(|_| bad())?;
            }
            out.push(PredictionRecord {
                episode: f[0].to_owned(),
                task: String::new(),
                step: f[1].parse().map_err(|_| bad())?,
                phase: mp_library::Phase::parse(f[2]).ok_or_else(bad)?,
                key: String::new(),
                tcp: Some(from_row_major(&m)),
                fitness: f64::NAN,
                demo: String::new(),
                expert: None,
                message: None,
                object_instance: None,
                placement_instance: None,
                choice_margin: None,
                candidates: Vec::new(),
            });
        }
        Ok(out)
    } else {
        Ok(mp_library::predictions::read(path)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    #[test]
    fn a_turn_about_the_axis_is_right_only_for_a_symmetric_object() {
        let object = Pose::from_parts(
            Translation3::new(0.3, 0.1, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.4),
        );
        // A TCP 5 cm above the object's base, off its axis by 2 cm.
        let truth = object
            * Pose::from_parts(
                Translation3::new(0.02, 0.0, 0.05),
                UnitQuaternion::from_euler_angles(3.1, 0.0, 0.0),
            );
        let q = UnitQuaternion::from_axis_angle(&Unit::new_normalize(object.rotation * Vector3::z()), 1.2);
        let c = object.translation.vector;
        let mut turned = truth;
        turned.rotation = q * truth.rotation;
        turned.translation.vector = q * (truth.translation.vector - c) + c;
        let tol = (0.01, 10.0);
        let (t, r) = symmetric_error(&truth, &object, &turned, Symmetry::AxialZ, tol);
        assert!(t < 1e-3 && r < 0.2, "{t} {r}");
        let (t, r) = symmetric_error(&truth, &object, &turned, Symmetry::None, tol);
        assert!(t > 0.01 && r > 60.0, "{t} {r}");
        // Quarter turns: 90° is right, 45° is not.
        let turn = |deg: f64| {
            let q = UnitQuaternion::from_axis_angle(
                &Unit::new_normalize(object.rotation * Vector3::z()),
                deg.to_radians(),
            );
            let mut p = truth;
            p.rotation = q * truth.rotation;
            p.translation.vector = q * (truth.translation.vector - c) + c;
            p
        };
        let (t, r) = symmetric_error(&truth, &object, &turn(90.0), Symmetry::QuarterTurnZ, tol);
        assert!(t < 1e-6 && r < 1e-4, "{t} {r}");
        let (_, r) = symmetric_error(&truth, &object, &turn(45.0), Symmetry::QuarterTurnZ, tol);
        assert!(r > 10.0, "{r}");
        let (t, r) = symmetric_error(&truth, &object, &turn(180.0), Symmetry::HalfTurnZ, tol);
        assert!(t < 1e-6 && r < 1e-4, "{t} {r}");
        let (_, r) = symmetric_error(&truth, &object, &turn(90.0), Symmetry::HalfTurnZ, tol);
        assert!(r > 40.0, "{r}");
        // A tilt off the axis is wrong either way.
        let tilted = Pose::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_euler_angles(0.5, 0.0, 0.0),
        ) * truth;
        let (_, r) = symmetric_error(&truth, &object, &tilted, Symmetry::AxialZ, tol);
        assert!(r > 10.0, "{r}");
    }

    /// Each task is judged at its clearance: the charger's prongs much
    /// tighter than a plate in a rack, an unknown task at 1 cm / 10°.
    #[test]
    fn per_task_tolerances_follow_the_tasks_clearance() {
        assert_eq!(task_tolerance("plug-charger"), (0.002, 5.0));
        assert_eq!(task_tolerance("stack-blocks"), (0.005, 10.0));
        assert_eq!(task_tolerance("put-plate"), (0.01, 10.0));
        assert_eq!(task_tolerance("no-such-task"), (0.01, 10.0));
        for name in crate::tasks::task_names() {
            let (t, r) = task_tolerance(name);
            assert!(t > 0.0 && t <= 0.01 && r > 0.0 && r <= 10.0, "{name}");
        }
    }
}
