//! A demonstration sample, the paper's `(P_a, P_b, T_a, T_b, l)`: two
//! segmented parts, the poses that put them in their goal configuration,
//! and the language key under which the sample is looked up.

use crate::{Phase, PointCloud, Pose};

#[derive(Clone, Debug, PartialEq)]
pub struct DemoSample {
    /// Episode id: the source's content hash and the episode index.
    pub episode: String,
    pub task: String,
    pub source: String,
    pub source_hash: String,
    /// 1-based step of the episode.
    pub step: u32,
    pub phase: Phase,
    /// The language key, e.g. "place the mug on the plate".
    pub key: String,
    pub object: String,
    pub placement: String,
    pub part_a: PointCloud,
    pub part_b: PointCloud,
    pub t_a: Pose,
    pub t_b: Pose,
    pub voxel: f64,
    /// Milliseconds since the Unix epoch.
    pub created_at_ms: i64,
    pub tool_version: String,
}

impl DemoSample {
    /// `P_ab = T_a P_a ∪ T_b P_b`, and how many of its points come from
    /// part a (they come first).
    pub fn combined(&self) -> (PointCloud, usize) {
        let mut c = self.part_a.transformed(&self.t_a);
        let n = c.len();
        c.extend(&self.part_b.transformed(&self.t_b));
        (c, n)
    }
}

/// The language keys of the contract.
pub fn key_for(phase: Phase, object: &str, placement: &str) -> String {
    match phase {
        Phase::Pick => format!("pick up the {object}"),
        Phase::Preplace => format!("preplace the {object} on the {placement}"),
        Phase::Place => format!("place the {object} on the {placement}"),
    }
}
