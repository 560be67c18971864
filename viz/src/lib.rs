//! Rerun recordings of matchpolicy: what the policy saw, what it matched
//! and what it predicted, so that a failure can be looked at rather than
//! guessed at.
//!
//! - [`sink`]: where a recording goes (an .rrd file, a spawned viewer, a
//!   running one) and the blueprint it opens with.
//! - [`episode`]: one inferred episode: observed parts, the chosen demo's
//!   `P_ab`, the registered parts over it, predicted and expert grippers,
//!   the candidates table and a log of the choices.
//! - [`camera`]: what each camera saw (pinhole, colour, depth, mask) and
//!   what the front end removed.
//! - [`gripper`]: the gripper as a light outline.
//! - [`library`]: every demo sample of a library, by task and key.
//!
//! The world frame follows ROS: right-handed, z up, metres. This crate
//! speaks only `mp-library` types, so that the engine does not depend on
//! the viewer.

pub mod camera;
pub mod episode;
pub mod gripper;
pub mod library;
pub mod sink;

pub use camera::CameraView;
pub use episode::{CandidateView, EpisodeView, PhaseView, Segmented, StepView, log_episode, log_scene};
pub use rerun::RecordingStream;
pub use sink::{Layout, Sink, VizError, finish, open};

/// Colors that tell the two parts of a combined cloud apart.
pub(crate) const PART_A: [u8; 3] = [66, 135, 245];
pub(crate) const PART_B: [u8; 3] = [245, 130, 48];
