//! Synthetic data for matchpolicy's tests, benchmarks and quickstart.
//!
//! - [`rng`]: a small seeded generator, so every file is reproducible.
//! - [`mesh`]: colored triangle meshes built from boxes and cylinders, and
//!   area-uniform surface sampling.
//! - [`defects`]: what real rigs get wrong (calibration, mask bleed,
//!   flying pixels), recorded on demand over an unchanged ground truth.
//! - [`stereo`]: depth as an active stereo camera returns it (correlated
//!   noise, fattened edges, thin structures lost, holes).
//! - [`views`]: one-sided partial views, noise, random poses.
//! - [`pairs`]: the fixed registration benchmark set (PLY pairs with truth).
//! - [`ros`]: ROS 2 CDR payloads and `ros2msg` schemas.
//! - [`compressed`]: image_transport's jpeg, png and compressedDepth.
//! - [`foxglove`]: Foxglove's protobuf schemas, for sessions outside ROS.
//! - [`recording`]: MCAP writing, bare or as a rosbag2 directory.
//! - [`frames`]: colour and depth image files packed as a one-camera
//!   session (`mp-datasets pack-frames`).
//! - [`session`]: one simulated episode, written: it draws the scene
//!   (`scene`), plans the expert (`expert`), records the cameras and
//!   state as MCAP, and writes the truth sidecar.
//! - [`truth`]: the ground-truth sidecar, one serde type for its writer and readers.
//! - [`score`]: predictions judged against the sidecars, symmetry-aware.

pub mod compressed;
pub mod defects;
mod expert;
pub mod foxglove;
pub mod frames;
pub mod mesh;
pub mod pairs;
pub mod recording;
pub mod render;
pub mod rng;
pub mod ros;
mod scene;
pub mod score;
pub mod session;
pub mod stereo;
pub mod tasks;
pub mod truth;
pub mod views;

pub use mesh::{Mesh, shape, shape_names};
pub use rng::Rng;
