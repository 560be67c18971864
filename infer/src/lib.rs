//! matchpolicy's inference side.
//!
//! - [`registration`]: the point-cloud registration engine (FPFH, RANSAC,
//!   colored ICP) that Match Policy is built on.

pub mod registration;
