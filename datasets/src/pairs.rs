//! The registration benchmark set: for each shape and seed, a full colored
//! model (target) and a noisy one-sided view of it somewhere else in space
//! (source), with the true source→target transform.
//!
//! Written as PLY plus a `pairs.json` manifest so that any tool (ours,
//! Open3D, PCL) can be run on exactly the same clouds.

use std::path::{Path, PathBuf};

use mp_library::ply::{read_ply, write_ply};
use mp_library::pose::{from_row_major, to_row_major};
use mp_library::{PointCloud, Pose};
use serde::{Deserialize, Serialize};

use crate::views::{add_noise, partial_view, random_pose};
use crate::{Rng, shape};

/// Points per square metre of surface (one per 2 mm²), denser than the
/// 4 mm voxel so that downsampling, not sampling, sets the resolution.
pub const DENSITY: f64 = 5.0e5;

pub struct Pair {
    pub name: String,
    pub shape: String,
    pub source: PointCloud,
    pub target: PointCloud,
    /// Maps source points onto the target.
    pub truth: Pose,
}

#[derive(Serialize, Deserialize)]
pub struct ManifestEntry {
    pub name: String,
    pub shape: String,
    pub source: String,
    pub target: String,
    /// Row-major 4×4, source → target.
    pub transform: Vec<Vec<f64>>,
}

/// One pair: the model, and a view of it from a random side moved by a
/// random pose, with `noise` metres of Gaussian noise.
pub fn make_pair(shape_name: &str, seed: u64, noise: f64) -> Option<Pair> {
    let mesh = shape(shape_name)?;
    let mut rng = Rng::new(seed.wrapping_mul(1_000_003).wrapping_add(shape_name.len() as u64));
    let n = (mesh.area() * DENSITY).ceil() as usize;
    // Both clouds keep their true outward normals: a mesh has them, and a
    // depth camera's points can be oriented toward the camera. Registration
    // re-estimates normals and uses these only for the sign (as Open3D's
    // estimate_normals does with existing normals).
    let target = mesh.sample(n, &mut rng);
    let full = mesh.sample(n, &mut rng);
    // A table-top camera: any azimuth, 15-75° above the horizon, looking
    // down at the object. (Views from straight above or below see a single
    // flat face, which no registration can place.)
    let az = rng.range(0.0, 2.0 * std::f64::consts::PI);
    let el = rng.range(15f64.to_radians(), 75f64.to_radians());
    let dir = nalgebra::Vector3::new(-az.cos() * el.cos(), -az.sin() * el.cos(), -el.sin());
    let mut view = partial_view(&full, &dir, 0.002);
    add_noise(&mut view, noise, &mut rng);
    let g = random_pose(&mut rng, 0.3);
    let source = view.transformed(&g);
    Some(Pair {
        name: format!("{shape_name}-{seed:03}"),
        shape: shape_name.to_owned(),
        source,
        target,
        truth: g.inverse(),
    })
}

/// `per_shape` pairs of every shape.
pub fn benchmark_pairs(per_shape: usize, seed: u64, noise: f64) -> Vec<Pair> {
    crate::shape_names()
        .iter()
        .flat_map(|s| (0..per_shape).filter_map(move |k| make_pair(s, seed.wrapping_add(k as u64), noise)))
        .collect()
}

#[derive(Debug, thiserror::Error)]
pub enum PairsError {
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error(transparent)]
    Ply(#[from] mp_library::ply::PlyError),
    #[error("{path}: {message}")]
    Manifest { path: PathBuf, message: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PairsError + '_ {
    move |source| {
        PairsError::Io(mp_library::IoError {
            path: path.to_owned(),
            source,
        })
    }
}

/// Writes the pairs as PLY files and `pairs.json` under `dir`.
pub fn write_pairs(dir: &Path, pairs: &[Pair]) -> Result<(), PairsError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut manifest = Vec::new();
    for p in pairs {
        let (s, t) = (format!("{}-source.ply", p.name), format!("{}-target.ply", p.name));
        write_ply(dir.join(&s), &p.source)?;
        write_ply(dir.join(&t), &p.target)?;
        let m = to_row_major(&p.truth);
        manifest.push(ManifestEntry {
            name: p.name.clone(),
            shape: p.shape.clone(),
            source: s,
            target: t,
            transform: m.chunks(4).map(|r| r.to_vec()).collect(),
        });
    }
    let path = dir.join("pairs.json");
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| PairsError::Manifest {
        path: path.clone(),
        message: e.to_string(),
    })?;
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(())
}

/// Reads a directory written by [`write_pairs`] (or by anyone following
/// its manifest format).
pub fn read_pairs(dir: &Path) -> Result<Vec<Pair>, PairsError> {
    let path = dir.join("pairs.json");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let bad = |message: String| PairsError::Manifest {
        path: path.clone(),
        message,
    };
    let manifest: Vec<ManifestEntry> = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    manifest
        .into_iter()
        .map(|m| {
            let flat: Vec<f64> = m.transform.iter().flatten().copied().collect();
            let arr: [f64; 16] = flat
                .try_into()
                .map_err(|_| bad(format!("transform of '{}' is not 4x4", m.name)))?;
            Ok(Pair {
                source: read_ply(dir.join(&m.source))?,
                target: read_ply(dir.join(&m.target))?,
                truth: from_row_major(&arr),
                name: m.name,
                shape: m.shape,
            })
        })
        .collect()
}
