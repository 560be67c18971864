//! The session profile (`--profile FILE`): per-recording overrides of the
//! contract's default topics, frames and thresholds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraTopics {
    pub color: String,
    pub depth: String,
    pub info: String,
    /// The instance mask; without one the camera's points are segmented
    /// from geometry and colour ([`crate::segment`]).
    #[serde(default)]
    pub mask: Option<String>,
    /// The depth camera's own CameraInfo, where `depth` is in that
    /// camera's frame rather than registered to the colour image
    /// (realsense-ros's `depth/image_rect_raw`): the depth is then
    /// registered to the colour here, through the TF between the two
    /// frames.
    #[serde(default)]
    pub depth_info: Option<String>,
}

#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// Every key optional; `None` keeps the contract's default.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    pub world_frame: Option<String>,
    pub gripper_frame: Option<String>,
    pub gripper_joints: Option<Vec<String>>,
    pub closed_below: Option<f64>,
    pub depth_scale: Option<f64>,
    pub voxel: Option<f64>,
    pub joint_states_topic: Option<String>,
    /// A topic in protobuf or JSON (Foxglove has no joint-state schema)
    /// whose `gripper_field` holds the finger opening; when set, it
    /// replaces the joint states.
    pub gripper_topic: Option<String>,
    /// Dotted path of the opening in `gripper_topic`'s messages (a number,
    /// or a list whose sum is taken). Default "position".
    pub gripper_field: Option<String>,
    pub labels_topic: Option<String>,
    pub keyframes_topic: Option<String>,
    pub task_topic: Option<String>,
    pub gripper_mesh: Option<PathBuf>,
    pub cameras: Option<BTreeMap<String, CameraTopics>>,
    pub workspace: Option<Workspace>,
    pub object: Option<String>,
    pub placement: Option<String>,
    /// How instances are found: `auto` (masks where every camera has one),
    /// `masks` or `geometric`.
    pub segment: Option<crate::segment::Mode>,
}

#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
}

impl Profile {
    /// The profile a recorder wrote beside a recording, if any:
    /// `X.profile.toml` beside `X.mcap`, or beside a bag directory `X/`.
    pub fn beside(recording: &Path) -> Option<PathBuf> {
        let p = recording.with_extension("profile.toml");
        (p != recording && p.is_file()).then_some(p)
    }

    /// The profile to read `recording` with: `given` (`--profile`) if
    /// there is one, else the one beside the recording, else the defaults.
    /// This profile with the segmentation a command line asked for, if any.
    pub fn segmenting(mut self, mode: Option<crate::segment::Mode>) -> Self {
        if mode.is_some() {
            self.segment = mode;
        }
        self
    }

    pub fn for_recording(
        given: Option<&Profile>,
        recording: &Path,
    ) -> Result<(Profile, Option<PathBuf>), ProfileError> {
        if let Some(p) = given {
            return Ok((p.clone(), None));
        }
        match Self::beside(recording) {
            Some(path) => Ok((Self::load(&path)?, Some(path))),
            None => Ok((Profile::default(), None)),
        }
    }

    pub fn load(path: &Path) -> Result<Self, ProfileError> {
        let text = std::fs::read_to_string(path).map_err(|source| {
            ProfileError::Io(mp_library::IoError {
                path: path.to_owned(),
                source,
            })
        })?;
        let mut profile: Self = toml::from_str(&text).map_err(|e| ProfileError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        // A relative mesh path is the profile's neighbour, wherever the
        // tool is run from.
        if let (Some(mesh), Some(dir)) = (&profile.gripper_mesh, path.parent())
            && mesh.is_relative()
        {
            profile.gripper_mesh = Some(dir.join(mesh));
        }
        Ok(profile)
    }

    pub fn world(&self) -> &str {
        self.world_frame.as_deref().unwrap_or("world")
    }
    pub fn gripper(&self) -> &str {
        self.gripper_frame.as_deref().unwrap_or("tcp")
    }
    pub fn joint_states(&self) -> &str {
        self.joint_states_topic.as_deref().unwrap_or("/joint_states")
    }
    pub fn labels(&self) -> &str {
        self.labels_topic.as_deref().unwrap_or("/labels")
    }
    pub fn keyframes(&self) -> &str {
        self.keyframes_topic.as_deref().unwrap_or("/keyframes")
    }
    pub fn task(&self) -> &str {
        self.task_topic.as_deref().unwrap_or("/task")
    }
    pub fn depth_scale(&self) -> f64 {
        self.depth_scale.unwrap_or(0.001)
    }
    /// Whether `cameras` are segmented from geometry: asked for, or (by
    /// default) because one of them records no mask. `Err` names the
    /// first camera without a mask when masks were required.
    pub fn geometric(
        &self,
        cameras: &[crate::session::CameraStreams],
    ) -> Result<bool, crate::segment::SegmentError> {
        use crate::segment::Mode;
        let unmasked = cameras.iter().find(|c| c.topics.mask.is_none());
        match (self.segment.unwrap_or_default(), unmasked) {
            (Mode::Geometric, _) => Ok(true),
            (Mode::Auto, u) => Ok(u.is_some()),
            (Mode::Masks, None) => Ok(false),
            (Mode::Masks, Some(c)) => Err(crate::segment::SegmentError::MasksRequired {
                camera: c.name.clone(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_relative_gripper_mesh_is_the_profiles_neighbour() {
        let dir = std::env::temp_dir().join(format!("mp-profile-mesh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let rel = dir.join("rel.toml");
        std::fs::write(&rel, "gripper_mesh = \"meshes/hand.stl\"\n").expect("write");
        assert_eq!(
            Profile::load(&rel).expect("load").gripper_mesh,
            Some(dir.join("meshes/hand.stl"))
        );
        let abs = dir.join("abs.toml");
        std::fs::write(&abs, "gripper_mesh = \"/opt/robot/hand.obj\"\n").expect("write");
        assert_eq!(
            Profile::load(&abs).expect("load").gripper_mesh,
            Some(PathBuf::from("/opt/robot/hand.obj"))
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_profile_beside_the_recording_is_found_unless_one_is_given() {
        let dir = std::env::temp_dir().join(format!("mp-profile-beside-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let rec = dir.join("run.mcap");
        std::fs::write(&rec, b"").expect("rec");
        assert_eq!(Profile::beside(&rec), None);
        std::fs::write(dir.join("run.profile.toml"), "world_frame = \"map\"\n").expect("profile");
        let (p, from) = Profile::for_recording(None, &rec).expect("beside");
        assert_eq!((p.world(), from), ("map", Some(dir.join("run.profile.toml"))));
        let given = Profile::default();
        let (p, from) = Profile::for_recording(Some(&given), &rec).expect("given");
        assert_eq!((p.world(), from), ("world", None));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn parses_the_contract_example_and_rejects_typos() {
        let p: Profile = toml::from_str(
            r#"
world_frame = "map"
gripper_joints = ["a", "b"]
closed_below = 0.03
[cameras.front]
color = "/front/rgb"
depth = "/front/depth"
info = "/front/info"
mask = "/front/seg"
[workspace]
min = [-0.6, -0.6, -0.02]
max = [0.6, 0.6, 0.8]
"#,
        )
        .unwrap();
        assert_eq!(p.world(), "map");
        assert_eq!(p.gripper(), "tcp");
        assert_eq!(p.cameras.unwrap()["front"].depth, "/front/depth");
        assert!(toml::from_str::<Profile>("wrold_frame = \"x\"").is_err());
    }
}
