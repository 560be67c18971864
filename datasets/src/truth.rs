//! The ground-truth sidecar beside each generated recording (`name.json`
//! for `name.mcap`): one serde type, written by [`crate::session`] and read
//! by [`crate::score`] and the tests. Fields a scorer does not need default
//! when absent, so a sidecar another writer made with only the keyframes
//! and initial poses reads too.

use std::collections::BTreeMap;
use std::path::Path;

use mp_library::Pose;
use mp_library::pose::{from_row_major, to_row_major};
use serde::{Deserialize, Serialize};

use crate::tasks::Symmetry;

/// A pose as four rows of four (row-major), as the sidecar holds it.
pub type Rows = Vec<Vec<f64>>;

/// The rows of a pose.
pub fn rows(p: &Pose) -> Rows {
    to_row_major(p).chunks(4).map(|r| r.to_vec()).collect()
}

/// A pose from its rows; `None` unless they are 4 × 4 finite numbers.
pub fn pose(rows: &Rows) -> Option<Pose> {
    if rows.len() != 4 || rows.iter().any(|r| r.len() != 4) {
        return None;
    }
    let mut m = [0.0; 16];
    for (i, x) in rows.iter().flatten().enumerate() {
        m[i] = *x;
    }
    m.iter().all(|x| x.is_finite()).then(|| from_row_major(&m))
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct KeyframeTruth {
    /// Seconds from the recording's start.
    pub time: f64,
    pub tcp_world: Rows,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepTruth {
    #[serde(default)]
    pub step: usize,
    pub object: String,
    #[serde(default)]
    pub placement: String,
    /// By phase name: "pick", "preplace", "place".
    pub keyframes: BTreeMap<String, KeyframeTruth>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CameraTruth {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub k: [f64; 9],
    pub pose_world: Rows,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Truth {
    #[serde(default)]
    pub task: String,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub recording: String,
    #[serde(default)]
    pub world_frame: String,
    #[serde(default)]
    pub gripper_frame: String,
    pub symmetry: Symmetry,
    #[serde(default)]
    pub tolerance_translation_m: f64,
    #[serde(default)]
    pub tolerance_rotation_deg: f64,
    #[serde(default)]
    pub labels: BTreeMap<u16, String>,
    pub initial_poses_world: BTreeMap<String, Rows>,
    pub steps: Vec<StepTruth>,
    #[serde(default)]
    pub cameras: Vec<CameraTruth>,
}

impl Truth {
    /// Reads a sidecar; the error is the reader's message.
    pub fn read(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
        serde_json::from_str(&text).map_err(|e| e.to_string())
    }
}

impl Truth {
    /// The sidecar of one generated episode: what was recorded, where the
    /// parts started, the expert's keyframes and the cameras.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn of_episode(
        task: &crate::tasks::Task,
        seed: u64,
        recording: String,
        naming: &crate::session::Naming,
        labels: BTreeMap<u16, String>,
        poses: &[Pose],
        steps: Vec<StepTruth>,
        cameras: &[crate::render::Camera],
    ) -> Truth {
        Truth {
            task: task.name.into(),
            description: task.description.into(),
            seed,
            recording,
            world_frame: naming.world.clone(),
            gripper_frame: naming.tcp.clone(),
            symmetry: task.symmetry,
            tolerance_translation_m: task.tolerance.0,
            tolerance_rotation_deg: task.tolerance.1,
            labels,
            initial_poses_world: task
                .parts
                .iter()
                .zip(poses)
                .map(|(p, pose)| (p.name.to_owned(), rows(pose)))
                .collect(),
            steps,
            cameras: cameras
                .iter()
                .map(|c| CameraTruth {
                    name: c.name.clone(),
                    width: c.width,
                    height: c.height,
                    k: c.k(),
                    pose_world: rows(&c.pose),
                })
                .collect(),
        }
    }
}
