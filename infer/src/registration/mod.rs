//! Point-cloud registration: the engine Match Policy runs thousands of
//! times per episode.
//!
//! A pipeline of few, well-named stages, each with its own config whose
//! defaults derive from the voxel size:
//!
//! 1. [`normals`]: PCA normals, consistently oriented.
//! 2. [`fpfh`]: 33-bin FPFH features, Open3D's definition.
//! 3. [`correspondence`]: mutual nearest neighbours in feature space.
//! 4. [`ransac`]: the global guess, deterministic for a seed.
//! 5. [`icp`]: multi-scale colored (or point-to-plane) ICP refinement,
//!    kept only if it does not make the result worse.
//! 6. [`multistart`]: rotation-grid ICP for small or featureless clouds.
//! 7. [`level`]: a resting part's near-level pose levelled, and refined
//!    about the vertical only.
//!
//! [`prepared`] caches each cloud's pyramid so that one side can be reused
//! across many registrations; [`register`] runs the whole pipeline.

pub mod correspondence;
pub mod evaluate;
pub mod fixed_radius;
pub mod fpfh;
pub mod icp;
pub mod level;
pub mod multistart;
pub mod neighbors;
pub mod normals;
pub mod prepared;
pub mod ransac;
pub mod rigid;
pub mod symmetric;

mod pipeline;

use std::collections::BTreeMap;

use mp_library::{CloudError, Pose};

pub use correspondence::{CorrespondenceConfig, Matcher};
pub use evaluate::{Fit, Unseen};
pub use fpfh::FpfhConfig;
pub use icp::IcpConfig;
pub use multistart::MultistartConfig;
pub use normals::NormalConfig;
pub use pipeline::{ranking_cost, register, register_prepared, register_seeds, shape_score};
pub use prepared::PreparedCloud;
pub use ransac::RansacConfig;
pub use symmetric::SymmetricConfig;

/// Every stage's parameters. Build it with [`RegistrationConfig::for_voxel`]
/// and change what you must.
#[derive(Clone, Debug, PartialEq)]
pub struct RegistrationConfig {
    /// Base voxel size, metres. Default 0.004 (the paper's 4 mm).
    pub voxel: f64,
    pub normals: NormalConfig,
    pub fpfh: FpfhConfig,
    pub correspondence: CorrespondenceConfig,
    pub ransac: RansacConfig,
    pub icp: IcpConfig,
    pub multistart: MultistartConfig,
    pub symmetric: SymmetricConfig,
    /// Below this many points at the base voxel, features are computed at
    /// voxel/2 (if that level is denser): a small part then keeps enough
    /// points for FPFH to see shape. Default 600.
    pub fine_features_below: usize,
    /// Refine with ICP at all. Default true.
    pub refine: bool,
    /// Distance at which the score that chooses between candidates (the
    /// two-way truncated Chamfer distance) stops counting, metres.
    /// Default 10·voxel (4 cm at 4 mm): far enough that a mug's handle
    /// turned into the air costs more than a view's coverage lined up with
    /// the other view's (at 1 cm the wrong yaw won on 7 of 8 mug pairs).
    pub score_cap: f64,
    /// Metres of score that one unit of albedo disagreement (normalised
    /// gray level with the shading removed; see `Registration::
    /// color_disagreement`) weighs, where both clouds carry a print, when
    /// candidates, seeds and demos are ranked. Default 0.01.
    pub color_weight: f64,
    /// The same cap for the other direction (target points to the moved
    /// source). Default 2.5·voxel.
    pub score_cap_target: f64,
    /// Where set, the score counts a point that lies behind the other
    /// cloud's surface (a side the other's cameras did not see) at most
    /// this much (see `evaluate::Unseen`). Default `None`: every point
    /// counts its distance, as a pair of full scans wants.
    pub score_unseen: Option<Unseen>,
    /// Stop drawing RANSAC seeds once the two best guesses so far agree
    /// (within two voxels and 3°, the test that also keeps them from being
    /// refined twice): further seeds on the same correspondences land on
    /// the same mode, and on large clouds each costs a quarter of the
    /// registration. Seeds that disagree (a hard pair, a near-symmetric
    /// part) all run. Default true.
    pub stop_when_seeds_agree: bool,
    /// The vertical both clouds share, in their own (the caller's) frame,
    /// when both rest on a horizontal surface (a tabletop scene in a
    /// z-up world frame). Resting parts differ mostly by a turn about it,
    /// so the search adds a ring of starts about it (see
    /// `multistart::upright_grid`), and among poses that fit alike the
    /// one that keeps the part upright wins: a cube's 24 turns fit its
    /// view equally, but only the upright ones give a grasp from above,
    /// and a mug's handle, a few percent of its points, decides a yaw that
    /// the features of its body cannot. Default `None` (no prior: any
    /// rotation).
    pub up: Option<[f64; 3]>,
    /// Where `up` is set, a pose that tips it by at most this many degrees
    /// is levelled, and refined about the vertical only (see `level`): the
    /// part rests as its demo does, and the tilt is the depth's noise (a
    /// stereo rig tilts 2-5 cm parts by up to 13°; a part in another rest
    /// is tipped by 30° or more). Default 0 (off): the engine does not
    /// know which part is small enough for its tilt to be noise; the
    /// policy sets it for the objects it registers
    /// (`PolicyConfig::level_object_below`).
    pub level_below: f64,
    /// Where set, the choice between poses that differ by a large turn
    /// looks again at the points they disagree on (see [`TurnTest`]).
    /// Default `None`: the engine does not know which part's bulk is
    /// symmetric with a small feature deciding its turn; the policy sets
    /// it for the objects it registers (`PolicyConfig::object_turns`).
    pub turns: Option<TurnTest>,
}

/// A second look at the chosen pose's rivals, in voxels of score.
///
/// A mug's body is symmetric about its axis and its handle is a tenth of
/// its points: under two yaws 92-169° apart the mean over all points is
/// the body's noise, which a stereo rig makes as large as the handle's
/// share (on `policy-dev-stereo`'s mugs the wrong yaw came first on 3 of
/// 12 demo-test pairs, within 0.8 mm of the right one's score either
/// way). Here the candidates within `rival_slack` of the chosen one,
/// turned from it by `min_turn_deg` or more, as upright as it and not
/// near each other, are refined as it is; one that then scores within
/// `slack` of it and better by `gain` on the points the two poses
/// disagree on (those the turn between them moves off the part: the
/// handle) replaces it. A cube's or a peg's turns move too few points off
/// the part to judge.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TurnTest {
    /// Candidates (before the refinements that follow the choice) this
    /// many voxels above the chosen one are its rivals. Default 0.5.
    pub rival_slack: f64,
    /// Rivals refined at most. Default 2.
    pub rivals: usize,
    /// Degrees a rival must be turned from the chosen pose by. Default
    /// 60: a mug's wrong yaws were 92-169° from the right one; a rival
    /// nearer than that is the same fit's noise, which the refinements
    /// judge on all points (a square peg's rival 40° away won on its
    /// corners on the stereo rig: its pick 2 mm nearer the expert's, its
    /// place 5 mm farther).
    pub min_turn_deg: f64,
    /// A refined rival may score this many voxels worse overall. Default
    /// 0.25 (1 mm at 4 mm).
    pub slack: f64,
    /// And must score this many voxels better on the points of
    /// disagreement. Default 0.375 (1.5 mm at 4 mm): on those mugs the
    /// right yaw was 2.0-2.5 mm better there, a cube's turns differed by
    /// 0.1-0.25 mm, and a plate's (a placement, seen from one side) by
    /// 0.6-1.3 mm either way.
    pub gain: f64,
}

impl Default for TurnTest {
    fn default() -> Self {
        Self {
            rival_slack: 0.5,
            rivals: 2,
            min_turn_deg: 60.0,
            slack: 0.25,
            gain: 0.375,
        }
    }
}

impl RegistrationConfig {
    pub fn for_voxel(voxel: f64) -> Self {
        Self {
            voxel,
            normals: NormalConfig::for_voxel(voxel),
            fpfh: FpfhConfig::for_voxel(voxel),
            correspondence: CorrespondenceConfig::default(),
            ransac: RansacConfig::for_voxel(voxel),
            icp: IcpConfig::for_voxel(voxel),
            multistart: MultistartConfig::for_voxel(voxel),
            symmetric: SymmetricConfig::for_voxel(voxel),
            fine_features_below: 600,
            refine: true,
            score_cap: 10.0 * voxel,
            score_cap_target: 2.5 * voxel,
            color_weight: 0.01,
            score_unseen: None,
            stop_when_seeds_agree: true,
            up: None,
            level_below: 0.0,
            turns: None,
        }
    }
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self::for_voxel(0.004)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RegistrationError {
    #[error("voxel size must be a positive, finite number of metres, got {0}")]
    InvalidVoxel(f64),
    #[error(transparent)]
    Cloud(#[from] CloudError),
}

/// A stored point (f32, the clouds' storage) as an f64 vector (the
/// arithmetic's).
#[inline]
pub(crate) fn v3(p: [f32; 3]) -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

/// The points' centroid (the origin for none), summed in order in `f64`.
pub(crate) fn centre(points: &[[f32; 3]]) -> nalgebra::Vector3<f64> {
    let n = points.len().max(1) as f64;
    points.iter().map(|p| v3(*p)).sum::<nalgebra::Vector3<f64>>() / n
}

pub(crate) fn check_voxel(voxel: f64) -> Result<(), RegistrationError> {
    if voxel.is_finite() && voxel > 0.0 {
        Ok(())
    } else {
        Err(RegistrationError::InvalidVoxel(voxel))
    }
}

/// Which path of the pipeline produced a registration's transform.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Strategy {
    /// A RANSAC guess, unrefined (refinement made it worse).
    Ransac,
    /// A RANSAC guess refined by ICP.
    RansacIcp,
    /// A start of the rotation grid, unrefined.
    Multistart,
    /// A start of the rotation grid refined by ICP.
    MultistartIcp,
    /// A start of the ring about the vertical (`RegistrationConfig::up`)
    /// refined by ICP.
    UprightIcp,
    /// Nothing worked (no guess at all): the identity.
    None,
}

impl Strategy {
    /// The name printed and written in JSON ("ransac+icp", ...).
    pub fn name(self) -> &'static str {
        match self {
            Strategy::Ransac => "ransac",
            Strategy::RansacIcp => "ransac+icp",
            Strategy::Multistart => "multistart",
            Strategy::MultistartIcp => "multistart+icp",
            Strategy::UprightIcp => "upright+icp",
            Strategy::None => "none",
        }
    }
}

impl std::fmt::Display for Strategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The outcome of one registration.
#[derive(Clone, Debug, PartialEq)]
pub struct Registration {
    /// Maps source points onto the target.
    pub transform: Pose,
    /// Share of source points (at the base voxel) with a target point (at
    /// voxel/2) within the RANSAC correspondence distance.
    pub fitness: f64,
    pub inlier_rmse: f64,
    /// The score the transform was chosen on: the two-way truncated
    /// Chamfer distance between the clouds at the base voxel, metres
    /// (lower is better). Comparable across seeds and demos of one
    /// observation, which is how the policy uses it.
    pub score: f64,
    /// Mean albedo difference over the inliers (see `Level::albedo`),
    /// where both clouds carry a print; `None` otherwise. What tells the
    /// two turns of a printed, geometrically symmetric part apart.
    pub color_disagreement: Option<f64>,
    /// Target size over source size, as the last (scaled, symmetric)
    /// refinement estimated it; the transform itself is rigid.
    pub scale: f64,
    pub ransac_iterations: usize,
    pub icp_iterations: usize,
    /// Whether the multi-start fallback ran (see [`MultistartConfig`]).
    pub multistart: bool,
    /// Whether the source is large and two RANSAC seeds agreed on where it
    /// goes (see `MultistartConfig::trust_agreeing_seeds_above`): a pose
    /// to trust even where a one-sided view keeps the fitness low.
    pub seeds_agree_on_large: bool,
    /// Which path produced the transform.
    pub strategy: Strategy,
    /// Wall time per stage, milliseconds. Stages whose inputs were already
    /// cached report 0.
    pub timings_ms: BTreeMap<&'static str, f64>,
}
