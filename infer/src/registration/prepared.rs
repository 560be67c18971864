//! A cloud made ready for registration, once.
//!
//! Match Policy registers every observation against every stored demo, so
//! the demo side (downsampling, normals, features, k-d trees, color
//! gradients) must be computed once and reused. A [`PreparedCloud`] holds a
//! three-level pyramid (2·voxel, voxel, voxel/2) and builds each piece the
//! first time a registration asks for it; `OnceLock` makes that safe and
//! deterministic when many registrations share one cloud across threads.

use std::sync::OnceLock;

use mp_library::{PointCloud, voxel_downsample};

use super::RegistrationError;
use super::fpfh::{Feature, FpfhConfig, compute_fpfh};
use super::icp::{IcpSource, IcpTarget, color_gradients, intensity};
use super::neighbors::KdTree;
use super::normals::{NormalConfig, Orientation, estimate_normals};

/// Voxel of each pyramid level, as a multiple of the base voxel.
pub const LEVEL_FACTORS: [f64; 3] = [2.0, 1.0, 0.5];

/// One pyramid level: downsampled points with normals and a k-d tree.
pub struct Level {
    pub voxel: f64,
    pub cloud: PointCloud,
    pub tree: KdTree,
    pub intensity: Option<Vec<f32>>,
    gradients: OnceLock<Option<Vec<[f32; 3]>>>,
    features: OnceLock<Vec<Feature>>,
}

impl Level {
    pub fn points(&self) -> &[[f32; 3]] {
        &self.cloud.points
    }

    pub fn normals(&self) -> &[[f32; 3]] {
        self.cloud.normals.as_deref().unwrap_or(&[])
    }

    /// FPFH features at this level (radius scaled from `base` to this
    /// level's voxel).
    pub fn features(&self, base: &FpfhConfig, base_voxel: f64) -> &[Feature] {
        self.features.get_or_init(|| {
            let s = self.voxel / base_voxel;
            let cfg = FpfhConfig {
                radius: base.radius * s,
                max_neighbors: base.max_neighbors,
            };
            compute_fpfh(self.points(), self.normals(), &self.tree, &cfg)
        })
    }

    pub fn features_ready(&self) -> bool {
        self.features.get().is_some()
    }

    pub fn as_source(&self) -> IcpSource<'_> {
        IcpSource {
            points: self.points(),
            intensity: self.intensity.as_deref(),
        }
    }

    /// The level as an ICP target; color gradients are computed on first use
    /// with a radius of twice the correspondence distance (Open3D's choice).
    pub fn as_target(&self, max_correspondence_distance: f64) -> IcpTarget<'_> {
        let grads = self.gradients.get_or_init(|| {
            self.intensity.as_ref().map(|inten| {
                color_gradients(
                    self.points(),
                    self.normals(),
                    inten,
                    &self.tree,
                    2.0 * max_correspondence_distance,
                    30,
                )
            })
        });
        IcpTarget {
            points: self.points(),
            normals: self.normals(),
            tree: &self.tree,
            color: match (&self.intensity, grads) {
                (Some(i), Some(g)) => Some((i.as_slice(), g.as_slice())),
                _ => None,
            },
        }
    }
}

/// A validated cloud and its lazily built pyramid.
pub struct PreparedCloud {
    raw: PointCloud,
    voxel: f64,
    normals: NormalConfig,
    viewpoint: Option<[f64; 3]>,
    levels: [OnceLock<Level>; 3],
}

impl PreparedCloud {
    /// `what` names the cloud in errors ("source", "target").
    pub fn new(
        cloud: &PointCloud,
        voxel: f64,
        normals: &NormalConfig,
        viewpoint: Option<[f64; 3]>,
        what: &'static str,
    ) -> Result<Self, RegistrationError> {
        super::check_voxel(voxel)?;
        cloud.validate(what, 3)?;
        Ok(Self {
            raw: cloud.clone(),
            voxel,
            normals: normals.clone(),
            viewpoint,
            levels: [OnceLock::new(), OnceLock::new(), OnceLock::new()],
        })
    }

    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    pub fn raw(&self) -> &PointCloud {
        &self.raw
    }

    pub fn level_ready(&self, k: usize) -> bool {
        self.levels[k].get().is_some()
    }

    /// Pyramid level `k` (0: 2·voxel, 1: voxel, 2: voxel/2).
    pub fn level(&self, k: usize) -> &Level {
        self.levels[k].get_or_init(|| {
            let v = self.voxel * LEVEL_FACTORS[k];
            let cloud = voxel_downsample(&self.raw, v);
            let tree = KdTree::new(&cloud.points);
            let s = v / self.voxel;
            let cfg = NormalConfig {
                radius: self.normals.radius * s,
                max_neighbors: self.normals.max_neighbors,
            };
            let orientation = match (&cloud.normals, self.viewpoint) {
                (Some(h), _) => Orientation::Hint(h),
                (None, Some(v)) => Orientation::Toward(v),
                (None, None) => {
                    let c = self.raw.centroid();
                    Orientation::AwayFrom([c.x, c.y, c.z])
                }
            };
            let normals = estimate_normals(&cloud.points, &tree, &cfg, orientation);
            let intensity = cloud.colors.as_deref().map(intensity);
            Level {
                voxel: v,
                cloud: PointCloud {
                    normals: Some(normals),
                    ..cloud
                },
                tree,
                intensity,
                gradients: OnceLock::new(),
                features: OnceLock::new(),
            }
        })
    }
}
