//! A TF buffer: static and dynamic transforms, chained look-ups through the
//! frame tree, and interpolation (lerp + slerp) between stamps.

use std::collections::{BTreeMap, BTreeSet};

use mp_library::Pose;
use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::messages::{Nanos, TransformStamped};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TfError {
    #[error("no transform chain connects frame '{from}' to frame '{to}' (frames seen: {known})")]
    NoPath { from: String, to: String, known: String },
    #[error("transform {parent} -> {child} has no data within 0.5 s of t = {at:.3} s")]
    NoData { parent: String, child: String, at: f64 },
}

struct Edge {
    parent: String,
    is_static: bool,
    /// Sorted by stamp.
    samples: Vec<(Nanos, Pose)>,
}

#[derive(Default)]
pub struct TfBuffer {
    edges: BTreeMap<String, Edge>,
}

/// How far past its first or last sample a dynamic transform is held.
const HOLD: Nanos = 500_000_000;

/// The transform as a pose, or why it is not one: a rotation that is not
/// finite or has no length (an all-zero quaternion, which some writers use
/// for "unset"), or a translation that is not finite. A slightly
/// unnormalised quaternion is normalised, as tf2 does.
fn pose_of(t: &TransformStamped) -> Result<Pose, &'static str> {
    let [x, y, z, w] = t.rotation;
    let q = Quaternion::new(w, x, y, z);
    if !q.coords.iter().all(|c| c.is_finite()) || q.norm() < 1e-6 {
        return Err("rotation is not a finite, non-zero quaternion");
    }
    if !t.translation.iter().all(|c| c.is_finite()) {
        return Err("translation is not finite");
    }
    Ok(Pose::from_parts(
        Translation3::new(t.translation[0], t.translation[1], t.translation[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

impl TfBuffer {
    /// Adds one transform; one that is not a pose (see `pose_of`) is
    /// refused with the reason, and the buffer is unchanged.
    pub fn insert(&mut self, t: &TransformStamped, is_static: bool) -> Result<(), &'static str> {
        let pose = pose_of(t)?;
        let e = self.edges.entry(t.child.clone()).or_insert_with(|| Edge {
            parent: t.parent.clone(),
            is_static,
            samples: Vec::new(),
        });
        // A re-parented frame: the newest parent wins, as in tf2.
        if e.parent != t.parent {
            e.parent = t.parent.clone();
            e.samples.clear();
        }
        // Static only if every sample came from /tf_static.
        e.is_static &= is_static;
        e.samples.push((t.stamp, pose));
        Ok(())
    }

    /// Sorts samples; call once after all inserts.
    pub fn finish(&mut self) {
        for e in self.edges.values_mut() {
            e.samples.sort_by_key(|s| s.0);
        }
    }

    pub fn frames(&self) -> BTreeSet<String> {
        let mut f: BTreeSet<String> = self.edges.keys().cloned().collect();
        f.extend(self.edges.values().map(|e| e.parent.clone()));
        f
    }

    /// (parent, child, static, samples) of every edge.
    pub fn edges(&self) -> impl Iterator<Item = (&str, &str, bool, usize)> {
        self.edges
            .iter()
            .map(|(c, e)| (e.parent.as_str(), c.as_str(), e.is_static, e.samples.len()))
    }

    fn edge_at(&self, child: &str, t: Nanos) -> Result<Pose, TfError> {
        let e = &self.edges[child];
        let no_data = || TfError::NoData {
            parent: e.parent.clone(),
            child: child.to_owned(),
            at: t as f64 * 1e-9,
        };
        let s = &e.samples;
        if s.is_empty() {
            return Err(no_data());
        }
        if e.is_static || s.len() == 1 {
            return Ok(s[s.len() - 1].1);
        }
        let k = s.partition_point(|x| x.0 <= t);
        if k == 0 {
            return if s[0].0 - t <= HOLD {
                Ok(s[0].1)
            } else {
                Err(no_data())
            };
        }
        if k == s.len() {
            let last = s[k - 1];
            return if t - last.0 <= HOLD {
                Ok(last.1)
            } else {
                Err(no_data())
            };
        }
        let (a, b) = (s[k - 1], s[k]);
        let u = if b.0 > a.0 {
            (t - a.0) as f64 / (b.0 - a.0) as f64
        } else {
            0.0
        };
        let tr: Vector3<f64> = a.1.translation.vector.lerp(&b.1.translation.vector, u);
        let rot =
            a.1.rotation
                .try_slerp(&b.1.rotation, u, 1e-12)
                .unwrap_or(a.1.rotation);
        Ok(Pose::from_parts(Translation3::from(tr), rot))
    }

    /// Frames from `frame` up to its root, nearest first.
    fn chain(&self, frame: &str) -> Vec<String> {
        let mut out = vec![frame.to_owned()];
        let mut cur = frame.to_owned();
        while let Some(e) = self.edges.get(&cur) {
            if out.contains(&e.parent) {
                break; // a cycle in bad data
            }
            out.push(e.parent.clone());
            cur = e.parent.clone();
        }
        out
    }

    /// Pose of `frame` in `target` at time `t`: maps points of `frame` into
    /// `target`.
    pub fn lookup(&self, target: &str, frame: &str, t: Nanos) -> Result<Pose, TfError> {
        let up_src = self.chain(frame);
        let up_tgt = self.chain(target);
        let Some(common) = up_src.iter().find(|f| up_tgt.contains(f)).cloned() else {
            return Err(TfError::NoPath {
                from: frame.to_owned(),
                to: target.to_owned(),
                known: self.frames().into_iter().collect::<Vec<_>>().join(", "),
            });
        };
        let to_common = |chain: &[String]| -> Result<Pose, TfError> {
            let mut p = Pose::identity();
            for f in chain.iter().take_while(|f| **f != common) {
                p = self.edge_at(f, t)? * p;
            }
            Ok(p)
        };
        let a = to_common(&up_src)?;
        let b = to_common(&up_tgt)?;
        Ok(b.inverse() * a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tf(parent: &str, child: &str, stamp: Nanos, x: f64, yaw: f64) -> TransformStamped {
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        TransformStamped {
            stamp,
            parent: parent.into(),
            child: child.into(),
            translation: [x, 0.0, 0.0],
            rotation: [q.i, q.j, q.k, q.w],
        }
    }

    #[test]
    fn chains_and_interpolates() {
        let mut b = TfBuffer::default();
        for (t, is_static) in [
            (tf("map", "base", 0, 1.0, 0.0), true),
            (tf("base", "tcp", 0, 0.0, 0.0), false),
            (tf("base", "tcp", 1_000_000_000, 0.2, 1.0), false),
            (tf("map", "cam", 0, -1.0, 0.0), true),
        ] {
            b.insert(&t, is_static).unwrap();
        }
        b.finish();
        let p = b.lookup("map", "tcp", 500_000_000).unwrap();
        assert!((p.translation.x - 1.1).abs() < 1e-12);
        assert!((p.rotation.angle() - 0.5).abs() < 1e-12);
        // Across branches: tcp seen from the camera.
        let c = b.lookup("cam", "tcp", 0).unwrap();
        assert!((c.translation.x - 2.0).abs() < 1e-12);
        assert!(matches!(
            b.lookup("map", "nowhere", 0),
            Err(TfError::NoPath { .. })
        ));
        assert!(matches!(
            b.lookup("map", "tcp", 5_000_000_000),
            Err(TfError::NoData { .. })
        ));
    }

    #[test]
    fn transforms_that_are_not_poses_are_refused() {
        let mut b = TfBuffer::default();
        b.insert(&tf("map", "tcp", 0, 0.3, 0.0), false).unwrap();
        let mut zero = tf("map", "tcp", 1_000_000_000, 0.3, 0.0);
        zero.rotation = [0.0; 4];
        let mut nan_q = tf("map", "tcp", 2_000_000_000, 0.3, 0.0);
        nan_q.rotation[3] = f64::NAN;
        let mut nan_t = tf("map", "tcp", 3_000_000_000, f64::NAN, 0.0);
        nan_t.translation[1] = f64::INFINITY;
        for bad in [zero, nan_q, nan_t] {
            assert!(b.insert(&bad, false).is_err());
        }
        // A slightly unnormalised quaternion is normalised, as tf2 does.
        let mut loose = tf("map", "tcp", 4_000_000_000, 0.3, 0.0);
        loose.rotation[3] = 1.01;
        b.insert(&loose, false).unwrap();
        b.finish();
        // Only finite poses are left to interpolate between.
        for t in [0, 1_500_000_000, 2_500_000_000, 4_000_000_000] {
            let p = b.lookup("map", "tcp", t).unwrap();
            assert!(p.translation.vector.iter().all(|x| x.is_finite()));
            assert!(p.rotation.coords.iter().all(|x| x.is_finite()));
        }
    }
}
