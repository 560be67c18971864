//! matchpolicy's inference side.
//!
//! - [`registration`]: the point-cloud registration engine (FPFH, RANSAC,
//!   colored ICP) that Match Policy is built on.
//! - [`policy`]: the Match Policy itself, demos prepared once per run.
//! - [`identity`]: a step's object and placement among unlabelled
//!   instances, by size and colour against the demos.
//! - [`pair_set`]: registration pair sets on disk and their
//!   symmetry-aware score (the benchmark's and the tests').

pub mod identity;
pub mod pair_set;
pub mod policy;
pub mod registration;
