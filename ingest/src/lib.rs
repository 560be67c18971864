//! Reading robot sessions recorded as plain ROS 2 MCAP (the contract in
//! `recording-conventions.md`).
//!
//! - [`cdr`], [`messages`]: CDR decoding of the contract's message types.
//! - [`images`]: raw and compressed images (ROS 2 and Foxglove) decoded to
//!   depth, instance ids and colour.
//! - [`foxglove`]: Foxglove's schemas, in protobuf or JSON.
//! - [`mcap_file`]: one MCAP file's records, every stated length checked,
//!   never mapped.
//! - [`session`]: an MCAP file or rosbag2 directory, read once.
//! - [`sqlite_bag`]: rosbag2's sqlite3 storage (`.db3`), carried over into
//!   MCAP.
//! - [`tf`]: the TF buffer (static + dynamic, chained, interpolated).
//! - [`profile`]: the session profile overriding topics and frames.
//! - [`keyframes`]: pick / preplace / place, annotated or discovered.
//! - [`batch`]: a batch of recordings into the library, one input at a time.
//! - [`alignment`]: the cameras' relative extrinsics refined on the scene
//!   they share.
//! - [`exposure`]: the cameras' colours brought to one exposure and white
//!   balance on the surfaces they share.
//! - [`silhouette`]: the cameras' slide along the table, from the parts'
//!   masks.
//! - [`grid`]: a hash grid for fixed-radius neighbours.
//! - [`perception`]: one frame set's images decoded and checked; spilled
//!   labels and flying points removed, within and across cameras.
//! - [`register`]: depth in the depth camera's own frame registered to
//!   the colour camera's pixels (realsense-ros without `align_depth`).
//! - [`temporal`]: a still scene's frames of one camera fused into one
//!   depth image (per-pixel median within a label).
//! - [`thin`]: thin parts the depth lost (labelled pixels without depth)
//!   found again along their rays, where the other cameras agree.
//! - [`clouds`]: segmented world-frame clouds fused over cameras.
//! - [`segment`]: instances from geometry and colour where a recording has
//!   no masks: the supporting plane, the gripper's points, the parts.
//! - [`gripper_mesh`]: the profile's gripper mesh (OBJ, STL, PLY) as a cloud.
//! - [`demos`]: object and placement, and the demo samples of each step.
//! - [`lerobot`]: sessions exported as a LeRobot v3.0 dataset, keyframes
//!   included.

pub mod alignment;
pub mod batch;
pub mod cdr;
pub mod clouds;
pub mod demos;
pub mod exposure;
pub mod foxglove;
pub mod grid;
pub mod gripper_mesh;
pub mod images;
pub mod keyframes;
pub mod lerobot;
pub mod mcap_file;
pub mod messages;
pub mod perception;
pub mod profile;
pub mod register;
pub mod segment;
pub mod session;
pub mod silhouette;
pub mod sqlite_bag;
pub mod temporal;
pub mod tf;
pub mod thin;

pub use keyframes::{Origin, Phase, Step, keyframes};
pub use profile::Profile;
pub use session::Session;
