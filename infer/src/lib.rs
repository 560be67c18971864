//! matchpolicy's inference side.
//!
//! - [`registration`]: the point-cloud registration engine (FPFH, RANSAC,
//!   colored ICP) that Match Policy is built on.
//! - [`policy`]: the Match Policy itself, demos prepared once per run.

pub mod policy;
pub mod registration;
