//! A point cloud as registration sees it.
//!
//! Positions are `f32`: clouds of a table-top scene span a metre or so, where
//! `f32` resolves well under a micrometre, and half the memory of `f64`
//! matters once a library holds thousands of samples. Arithmetic that
//! accumulates (centroids, covariances, Gauss-Newton systems) is done in
//! `f64` by the code that needs it.

use nalgebra::Vector3;

/// Points with optional per-point colors (RGB, 0-255) and unit normals.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub points: Vec<[f32; 3]>,
    pub colors: Option<Vec<[u8; 3]>>,
    pub normals: Option<Vec<[f32; 3]>>,
}

/// Why a cloud cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CloudError {
    #[error("the {what} cloud is empty")]
    Empty { what: &'static str },
    #[error("the {what} cloud has {got} points, at least {need} are needed")]
    TooFewPoints {
        what: &'static str,
        got: usize,
        need: usize,
    },
    #[error("the {what} cloud has a non-finite coordinate at point {index}")]
    NonFinite { what: &'static str, index: usize },
    #[error("the {what} cloud has {got} {attribute} for {points} points")]
    LengthMismatch {
        what: &'static str,
        attribute: &'static str,
        got: usize,
        points: usize,
    },
    #[error("the {what} cloud has no normals, and this step needs them")]
    MissingNormals { what: &'static str },
}

impl PointCloud {
    pub fn from_points(points: Vec<[f32; 3]>) -> Self {
        Self {
            points,
            colors: None,
            normals: None,
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn has_colors(&self) -> bool {
        self.colors.is_some()
    }

    pub fn has_normals(&self) -> bool {
        self.normals.is_some()
    }

    /// Checks what every consumer assumes: at least `min_points` points, all
    /// coordinates finite, attribute arrays as long as the positions.
    /// `what` names the cloud in the error ("source", "target", ...).
    pub fn validate(&self, what: &'static str, min_points: usize) -> Result<(), CloudError> {
        if self.points.is_empty() {
            return Err(CloudError::Empty { what });
        }
        if self.points.len() < min_points {
            return Err(CloudError::TooFewPoints {
                what,
                got: self.points.len(),
                need: min_points,
            });
        }
        if let Some(index) = self.points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
            return Err(CloudError::NonFinite { what, index });
        }
        let n = self.points.len();
        if let Some(c) = &self.colors
            && c.len() != n
        {
            return Err(CloudError::LengthMismatch {
                what,
                attribute: "colors",
                got: c.len(),
                points: n,
            });
        }
        if let Some(nr) = &self.normals
            && nr.len() != n
        {
            return Err(CloudError::LengthMismatch {
                what,
                attribute: "normals",
                got: nr.len(),
                points: n,
            });
        }
        Ok(())
    }

    /// Mean of the positions, in `f64` so that large clouds do not lose bits.
    pub fn centroid(&self) -> Vector3<f64> {
        if self.points.is_empty() {
            return Vector3::zeros();
        }
        let mut s = Vector3::<f64>::zeros();
        for p in &self.points {
            s += Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        }
        s / self.points.len() as f64
    }

    /// The cloud moved by `pose`: positions transformed, normals rotated.
    pub fn transformed(&self, pose: &crate::Pose) -> Self {
        let m = pose.to_homogeneous().cast::<f32>();
        let r = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        let points = self
            .points
            .iter()
            .map(|p| {
                let q = r * Vector3::from(*p) + t;
                [q.x, q.y, q.z]
            })
            .collect();
        let normals = self.normals.as_ref().map(|ns| {
            ns.iter()
                .map(|n| {
                    let q = r * Vector3::from(*n);
                    [q.x, q.y, q.z]
                })
                .collect()
        });
        Self {
            points,
            colors: self.colors.clone(),
            normals,
        }
    }

    /// Appends `other`; attributes survive only if both clouds have them
    /// (or this one is empty), since a half-colored cloud would lie.
    pub fn extend(&mut self, other: &PointCloud) {
        let was_empty = self.points.is_empty();
        self.colors = match (self.colors.take(), &other.colors) {
            (Some(mut a), Some(b)) => {
                a.extend_from_slice(b);
                Some(a)
            }
            (None, Some(b)) if was_empty => Some(b.clone()),
            _ => None,
        };
        self.normals = match (self.normals.take(), &other.normals) {
            (Some(mut a), Some(b)) => {
                a.extend_from_slice(b);
                Some(a)
            }
            (None, Some(b)) if was_empty => Some(b.clone()),
            _ => None,
        };
        self.points.extend_from_slice(&other.points);
    }

    /// The points at `indices`, with their attributes.
    pub fn select(&self, indices: &[usize]) -> Self {
        Self {
            points: indices.iter().map(|&i| self.points[i]).collect(),
            colors: self
                .colors
                .as_ref()
                .map(|c| indices.iter().map(|&i| c[i]).collect()),
            normals: self
                .normals
                .as_ref()
                .map(|n| indices.iter().map(|&i| n[i]).collect()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_names_the_problem() {
        let empty = PointCloud::default();
        assert_eq!(
            empty.validate("source", 3),
            Err(CloudError::Empty { what: "source" })
        );
        let two = PointCloud::from_points(vec![[0.0; 3], [1.0; 3]]);
        assert!(matches!(
            two.validate("target", 3),
            Err(CloudError::TooFewPoints { got: 2, need: 3, .. })
        ));
        let nan = PointCloud::from_points(vec![[0.0; 3], [f32::NAN, 0.0, 0.0], [1.0; 3]]);
        assert_eq!(
            nan.validate("source", 3),
            Err(CloudError::NonFinite {
                what: "source",
                index: 1
            })
        );
        let mut short = PointCloud::from_points(vec![[0.0; 3]; 3]);
        short.colors = Some(vec![[0; 3]; 2]);
        assert!(matches!(
            short.validate("source", 3),
            Err(CloudError::LengthMismatch {
                attribute: "colors",
                ..
            })
        ));
    }

    #[test]
    fn transformed_moves_points_and_turns_normals() {
        let mut c = PointCloud::from_points(vec![[1.0, 0.0, 0.0]]);
        c.normals = Some(vec![[1.0, 0.0, 0.0]]);
        let pose = crate::Pose::new(
            nalgebra::Vector3::new(0.0, 0.0, 1.0),
            nalgebra::Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        let m = c.transformed(&pose);
        let p = m.points[0];
        assert!((p[0]).abs() < 1e-6 && (p[1] - 1.0).abs() < 1e-6 && (p[2] - 1.0).abs() < 1e-6);
        let n = m.normals.unwrap()[0];
        assert!((n[1] - 1.0).abs() < 1e-6 && n[2].abs() < 1e-6);
    }

    #[test]
    fn extend_drops_attributes_only_one_side_has() {
        let mut a = PointCloud::from_points(vec![[0.0; 3]]);
        a.colors = Some(vec![[1, 2, 3]]);
        let b = PointCloud::from_points(vec![[1.0; 3]]);
        a.extend(&b);
        assert_eq!(a.len(), 2);
        assert!(a.colors.is_none());
        let mut e = PointCloud::default();
        let mut c = PointCloud::from_points(vec![[1.0; 3]]);
        c.colors = Some(vec![[9, 9, 9]]);
        e.extend(&c);
        assert_eq!(e.colors, Some(vec![[9, 9, 9]]));
    }
}
