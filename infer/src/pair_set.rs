//! Registration pair sets on disk, and their symmetry-aware score.
//!
//! Two manifests are read, both a `pairs.json` beside PLY files:
//! - the project's own (`mp-datasets registration-pairs`): a JSON array of
//!   `{name, shape, source, target, transform}`, objects without symmetry;
//! - the foreign development format (`../shared/pairs-dev`): an object
//!   whose `pairs` hold `{id, task, object, source, target, gt, symmetry,
//!   T_obj_source, T_obj_target, size_source}`.
//!
//! The score is `score_pairs.py`'s, so that numbers printed here and
//! numbers from that script agree: the error against the closest pose the
//! object's symmetry allows (turns of order n about an axis of the object
//! frame, 0.1° steps for a continuous one, the 24 turns of a cube whose
//! half extents are equal), rotation in degrees and translation measured
//! at the source cloud's centroid, the closest chosen by
//! `translation / 1 cm + rotation in degrees`.

use std::path::{Path, PathBuf};

use mp_library::ply::{PlyError, read_ply};
use mp_library::pose::from_row_major;
use mp_library::{PointCloud, Pose};
use nalgebra::{Matrix3, Point3, Rotation3, Unit, UnitQuaternion, Vector3};
use serde::Deserialize;

#[derive(Debug, thiserror::Error)]
pub enum PairSetError {
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error("{path}: not a pair manifest: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: pair {id}: {what}")]
    Pair { path: PathBuf, id: String, what: String },
    #[error(transparent)]
    Ply(#[from] PlyError),
}

/// One pair: the source, the target and every transform that counts as
/// right (the truth and its symmetric equivalents).
#[derive(Clone, Debug)]
pub struct Pair {
    pub id: String,
    /// What the pair is of ("mug", "peg"; the shape for our own set):
    /// results are grouped by it.
    pub object: String,
    pub source: PathBuf,
    pub target: PathBuf,
    /// Maps source points onto the target; `equivalents[0]` is the truth
    /// as written.
    pub equivalents: Vec<Pose>,
}

impl Pair {
    pub fn truth(&self) -> &Pose {
        &self.equivalents[0]
    }

    pub fn load(&self) -> Result<(PointCloud, PointCloud), PairSetError> {
        Ok((read_ply(&self.source)?, read_ply(&self.target)?))
    }

    /// `(rotation degrees, translation metres)` of `estimate` against the
    /// closest right answer, translation measured at `centroid` (the source
    /// cloud's, as `score_pairs.py` does).
    pub fn error(&self, estimate: &Pose, centroid: &Vector3<f64>) -> (f64, f64) {
        self.closest(estimate, centroid)
            .map_or((f64::INFINITY, f64::INFINITY), |(_, r, t)| (r, t))
    }

    /// The right answer closest to `estimate` (1 cm counting as 1°), with
    /// the error against it as in [`Pair::error`].
    pub fn closest(&self, estimate: &Pose, centroid: &Vector3<f64>) -> Option<(&Pose, f64, f64)> {
        let c = Point3::from(*centroid);
        let pc = estimate * c;
        self.equivalents
            .iter()
            .map(|g| {
                let t = (pc - g * c).norm();
                let r = estimate.rotation.angle_to(&g.rotation).to_degrees();
                (t / 0.01 + r, g, r, t)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, g, r, t)| (g, r, t))
    }
}

#[derive(Deserialize)]
struct OwnEntry {
    name: String,
    shape: String,
    source: String,
    target: String,
    transform: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
struct ForeignSet {
    pairs: Vec<ForeignEntry>,
}

#[derive(Deserialize)]
struct ForeignEntry {
    id: String,
    #[serde(default)]
    task: String,
    object: String,
    source: String,
    target: String,
    gt: Vec<Vec<f64>>,
    symmetry: Option<ForeignSymmetry>,
    #[serde(rename = "T_obj_source")]
    t_obj_source: Option<Vec<Vec<f64>>>,
    #[serde(rename = "T_obj_target")]
    t_obj_target: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    size_source: Vec<f64>,
}

#[derive(Deserialize)]
struct ForeignSymmetry {
    axis: [f64; 3],
    order: u32,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum Manifest {
    Own(Vec<OwnEntry>),
    Foreign(ForeignSet),
}

fn matrix(rows: &[Vec<f64>], path: &Path, id: &str, what: &str) -> Result<Pose, PairSetError> {
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    let arr: [f64; 16] = flat.try_into().map_err(|_| PairSetError::Pair {
        path: path.to_owned(),
        id: id.to_owned(),
        what: format!("{what} is not 4x4"),
    })?;
    if arr.iter().any(|v| !v.is_finite()) {
        return Err(PairSetError::Pair {
            path: path.to_owned(),
            id: id.to_owned(),
            what: format!("{what} is not finite"),
        });
    }
    Ok(from_row_major(&arr))
}

/// The 24 proper rotations of a cube: signed permutation matrices with
/// determinant +1.
pub fn cube_turns() -> Vec<UnitQuaternion<f64>> {
    let perms = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
    let mut out = Vec::with_capacity(24);
    for p in perms {
        for signs in 0..8u32 {
            let mut m = Matrix3::zeros();
            for (i, &j) in p.iter().enumerate() {
                m[(i, j)] = if signs >> i & 1 == 1 { -1.0 } else { 1.0 };
            }
            if m.determinant() > 0.0 {
                out.push(UnitQuaternion::from_rotation_matrix(
                    &Rotation3::from_matrix_unchecked(m),
                ));
            }
        }
    }
    out
}

/// Reads `dir/pairs.json` in either format.
pub fn read_pair_set(dir: &Path) -> Result<Vec<Pair>, PairSetError> {
    let path = dir.join("pairs.json");
    let text = std::fs::read_to_string(&path).map_err(|source| {
        PairSetError::Io(mp_library::IoError {
            path: path.clone(),
            source,
        })
    })?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|source| PairSetError::Json {
        path: path.clone(),
        source,
    })?;
    match manifest {
        Manifest::Own(entries) => entries
            .into_iter()
            .map(|e| {
                Ok(Pair {
                    equivalents: vec![matrix(&e.transform, &path, &e.name, "transform")?],
                    id: e.name,
                    object: e.shape,
                    source: dir.join(e.source),
                    target: dir.join(e.target),
                })
            })
            .collect(),
        Manifest::Foreign(set) => {
            set.pairs
                .into_iter()
                .map(|e| {
                    let gt = matrix(&e.gt, &path, &e.id, "gt")?;
                    let cube = e.size_source.len() == 3 && {
                        let (lo, hi) = e
                            .size_source
                            .iter()
                            .fold((f64::MAX, f64::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
                        hi - lo < 1e-9
                    };
                    let turns: Vec<UnitQuaternion<f64>> = if cube {
                        cube_turns()
                    } else if let Some(s) = &e.symmetry {
                        let axis = Unit::new_normalize(Vector3::from(s.axis));
                        let n = if s.order == 0 { 3600 } else { s.order };
                        (0..n)
                            .map(|k| {
                                UnitQuaternion::from_axis_angle(
                                    &axis,
                                    std::f64::consts::TAU * k as f64 / n as f64,
                                )
                            })
                            .collect()
                    } else {
                        Vec::new()
                    };
                    let equivalents =
                        match (&e.t_obj_source, &e.t_obj_target, turns.is_empty()) {
                            (Some(ts), Some(tt), false) => {
                                let ts = matrix(ts, &path, &e.id, "T_obj_source")?;
                                let tt = matrix(tt, &path, &e.id, "T_obj_target")?;
                                // The truth first, then every turn of the object.
                                std::iter::once(gt)
                                    .chain(turns.iter().map(|q| {
                                        tt * Pose::from_parts(Default::default(), *q) * ts.inverse()
                                    }))
                                    .collect()
                            }
                            _ => vec![gt],
                        };
                    Ok(Pair {
                        id: e.id,
                        object: if e.task.is_empty() {
                            e.object
                        } else {
                            format!("{}/{}", e.task, e.object)
                        },
                        source: dir.join(e.source),
                        target: dir.join(e.target),
                        equivalents,
                    })
                })
                .collect()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cube_has_24_distinct_turns() {
        let t = cube_turns();
        assert_eq!(t.len(), 24);
        for (i, a) in t.iter().enumerate() {
            for b in &t[i + 1..] {
                assert!(a.angle_to(b) > 1.0, "two turns coincide");
            }
        }
    }

    #[test]
    fn a_quarter_turn_of_a_square_peg_is_right_and_a_tilt_is_not() {
        let dir = std::env::temp_dir().join(format!("mp-pairset-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let id = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
        let json = format!(
            r#"{{"pairs":[{{"id":"a","task":"t","object":"peg","source":"s.ply","target":"t.ply","gt":{id},
            "symmetry":{{"axis":[0,0,1],"order":4}},"T_obj_source":{id},"T_obj_target":{id},"size_source":[1,1,3]}}]}}"#
        );
        std::fs::write(dir.join("pairs.json"), json).unwrap();
        let set = read_pair_set(&dir).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(set[0].equivalents.len(), 5);
        let c = Vector3::zeros();
        let quarter = Pose::from_parts(
            Default::default(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        let (r, t) = set[0].error(&quarter, &c);
        assert!(r < 1e-6 && t < 1e-9, "{r} {t}");
        let tilt = Pose::from_parts(
            Default::default(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
        );
        assert!(set[0].error(&tilt, &c).0 > 89.0);
    }
}
