//! From a session's keyframes and clouds to demo samples, as the contract
//! defines them: which labelled instance is the object (nearest the TCP at
//! pick) and which the placement (nearest the moved object at place), and
//! the three samples of each step. A recording without masks has no
//! labels: its instances come from [`crate::segment`] and the two roles
//! from the demo's motion alone, named after the task and step.

use mp_library::{DemoSample, Phase, PointCloud, Pose, key_for};

use crate::clouds::{cloud_distance, gripper_model, observe_split};
use crate::keyframes::{KeyframeError, Step, keyframes};
use crate::messages::Nanos;
use crate::profile::Profile;
use crate::session::Session;

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error(transparent)]
    Keyframes(#[from] KeyframeError),
    #[error("no labels (vision_msgs/LabelInfo on {topic}): objects cannot be named")]
    NoLabels { topic: String },
    #[error("step {step}: no labelled object in view at t = {at:.3} s")]
    NoObject { step: usize, at: f64 },
    #[error("{0}")]
    NoCamera(String),
    #[error("step {step}: every camera's images failed at t = {at:.3} s: {causes}")]
    NoImages { step: usize, at: f64, causes: String },
    #[error("step {step}: no labelled placement near the {object} at the place keyframe")]
    NoPlacement { step: usize, object: String },
    #[error("step {step}: the profile names '{name}', which is not among the labels ({known})")]
    UnknownName {
        step: usize,
        name: String,
        known: String,
    },
    #[error("no task name: the recording has none on {topic}; pass --task")]
    NoTask { topic: String },
    #[error(transparent)]
    Segmentation(#[from] crate::segment::SegmentError),
    #[error("step {step}: {cause} (at t = {at:.3} s)")]
    NoPlane {
        step: usize,
        at: f64,
        cause: crate::segment::SegmentError,
    },
}

/// The names a mask-free demo gives its two roles: unique to the task and
/// step, so that two tasks' demos never share a key.
pub fn role_names(task: &str, step: usize) -> (String, String) {
    (
        format!("part picked in step {step} of '{task}'"),
        format!("part it is placed on in step {step} of '{task}'"),
    )
}

/// What one session yields.
pub struct Demonstration {
    pub task: String,
    pub steps: Vec<Step>,
    pub samples: Vec<DemoSample>,
    pub warnings: Vec<String>,
}

pub fn is_gripper(name: &str) -> bool {
    name.eq_ignore_ascii_case("gripper")
}

/// The start of each step's observation: the first frame set of the
/// episode for step 1, the first after the previous release for later
/// steps (half a second after the place keyframe, once the fingers are off
/// the object).
pub fn observation_times(session: &Session, steps: &[Step]) -> Vec<Nanos> {
    let first_frame = session
        .cameras
        .iter()
        .filter_map(|c| session.channels.get(&c.topics.depth).map(|ch| ch.first))
        .max()
        .unwrap_or(session.start);
    let mut out = vec![first_frame];
    for s in steps.iter().take(steps.len().saturating_sub(1)) {
        out.push(s.place.time + 500_000_000);
    }
    out
}

/// Derives the demo samples of `session`.
pub fn demonstration(
    session: &Session,
    profile: &Profile,
    task_override: Option<&str>,
    source: &str,
    source_hash: &str,
    created_at_ms: i64,
) -> Result<Demonstration, DemoError> {
    let task = task_override
        .map(str::to_owned)
        .or_else(|| session.task.clone())
        .ok_or_else(|| DemoError::NoTask {
            topic: profile.task().to_owned(),
        })?;
    let geometric = profile.geometric(&session.cameras)?;
    if session.labels.is_empty() && !geometric {
        return Err(DemoError::NoLabels {
            topic: profile.labels().to_owned(),
        });
    }
    let (steps, _) = keyframes(session, profile)?;
    if let Some(why) = session.no_camera() {
        return Err(DemoError::NoCamera(why));
    }
    let voxel = profile.voxel.unwrap_or(0.004);
    let mut warnings = Vec::new();
    let times = observation_times(session, &steps);
    let (views, splits) = observe_split(session, profile, &times, voxel, &mut warnings);
    // Without masks, what went with the object is told from the scene
    // after its release: the next step's observation, or one after the
    // last release where the recording goes on (its warnings are not the
    // steps': a recording may end at the release).
    let after_last = match (geometric, steps.last()) {
        (true, Some(last)) => {
            let t = last.place.time + 500_000_000;
            observe_split(session, profile, &[t], voxel, &mut Vec::new())
                .0
                .pop()
        }
        _ => None,
    };
    let gripper = match &profile.gripper_mesh {
        Some(p) => crate::gripper_mesh::load(p).unwrap_or_else(|e| {
            warnings.push(format!("gripper_mesh: {e}; using the built-in gripper"));
            gripper_model()
        }),
        None => gripper_model(),
    };
    let known = || session.labels.values().cloned().collect::<Vec<_>>().join(", ");
    let id_of = |name: &str, step: usize| -> Result<u32, DemoError> {
        session
            .labels
            .iter()
            .find(|(_, n)| *n == name)
            .map(|(id, _)| *id)
            .ok_or_else(|| DemoError::UnknownName {
                step,
                name: name.to_owned(),
                known: known(),
            })
    };
    let mut samples = Vec::new();
    // The instances each step moved, in order (see `with_hidden`).
    let mut moved = Vec::new();
    for (k, step) in steps.iter().enumerate() {
        let n = k + 1;
        let seen = if geometric {
            with_hidden_scene(&views, k, &moved, voxel)
        } else {
            with_hidden(&views, k, &moved)
        };
        let view = &seen;
        if view.is_empty() {
            // Nothing seen because nothing decoded: say why, not that the
            // scene is empty.
            let at = session.rel(times[k]);
            let when = format!("t = {at:.3} s");
            let failed: Vec<&str> = warnings
                .iter()
                .filter(|w| w.starts_with("camera '") && w.contains(&when))
                .map(String::as_str)
                .collect();
            if !session.cameras.is_empty() && failed.len() >= session.cameras.len() {
                return Err(DemoError::NoImages {
                    step: n,
                    at,
                    causes: failed.join("; "),
                });
            }
        }
        if let Some(Some(Err(cause))) = splits.get(k) {
            return Err(DemoError::NoPlane {
                step: n,
                at: session.rel(times[k]),
                cause: cause.clone(),
            });
        }
        let labelled = |id: &u32| geometric || session.labels.get(id).is_some_and(|l| !is_gripper(l));
        let roles = role_names(&task, n);
        let name_of = |id: u32, role: &String| -> String {
            if geometric {
                role.clone()
            } else {
                session.labels.get(&id).cloned().unwrap_or_default()
            }
        };
        let tcp_pick = PointCloud::from_points(vec![{
            let t = step.pick.tcp.translation.vector;
            [t.x as f32, t.y as f32, t.z as f32]
        }]);
        let object_id = match &profile.object {
            Some(name) if !geometric => id_of(name, n)?,
            _ => view
                .iter()
                .filter(|(id, _)| labelled(id))
                .map(|(id, c)| (*id, cloud_distance(c, &tcp_pick)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|x| x.0)
                .ok_or(DemoError::NoObject {
                    step: n,
                    at: session.rel(times[k]),
                })?,
        };
        moved.push(object_id);
        let object_name = name_of(object_id, &roles.0);
        let mut object = view.get(&object_id).cloned().ok_or(DemoError::NoObject {
            step: n,
            at: session.rel(times[k]),
        })?;
        let carry: Pose = step.place.tcp * step.pick.tcp.inverse();
        let after = views
            .get(k + 1)
            .or(after_last.as_ref())
            .filter(|_| geometric)
            .and_then(|scene| After::of(scene, voxel));
        let along = after
            .as_ref()
            .map_or_else(Vec::new, |a| carried_along(view, object_id, &carry, a, voxel));
        for id in &along {
            if let Some(c) = view.get(id) {
                object.extend(c);
            }
        }
        // The placement: the labelled instance nearest the object carried
        // to the place pose (never the object's own instance or a piece
        // that went along).
        let nearest = |moved: &PointCloud| {
            view.iter()
                .filter(|(id, _)| labelled(id) && **id != object_id && !along.contains(id))
                .map(|(id, c)| (*id, cloud_distance(c, moved)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
        };
        // Where part of the object's instance stayed (a door's frame), the
        // object is the part that went and the placement the instance as
        // the step found it (the frame with its door closed, and what went
        // along), if what stayed is nearer the carried part than any other
        // instance: a new scene shows the two as one instance too. It is
        // ranked by the part that stayed, so the object's own points never
        // win it; where another instance is nearer, the split is not kept.
        let split = after
            .as_ref()
            .and_then(|a| left_behind(&object, &carry, a))
            .filter(|(went, stayed)| {
                let moved = went.transformed(&carry);
                let own = cloud_distance(stayed, &moved);
                nearest(&moved).is_none_or(|(_, d)| own < d)
            });
        let (placement_id, placement) = match (&profile.placement, split) {
            (Some(name), _) if !geometric => {
                let id = id_of(name, n)?;
                (id, view.get(&id).cloned())
            }
            (_, Some((went, _))) => {
                let whole = std::mem::replace(&mut object, went);
                (object_id, Some(whole))
            }
            (_, None) => {
                let id = nearest(&object.transformed(&carry))
                    .map(|x| x.0)
                    .ok_or(DemoError::NoPlacement {
                        step: n,
                        object: object_name.clone(),
                    })?;
                (id, view.get(&id).cloned())
            }
        };
        let placement_name = name_of(placement_id, &roles.1);
        let placement = placement.ok_or(DemoError::NoPlacement {
            step: n,
            object: object_name.clone(),
        })?;
        let reach = cloud_distance(&object, &tcp_pick);
        if reach > GRASP_IN_VIEW {
            warnings.push(format!(
                "step {n}: at the pick the TCP is {:.1} cm from every point seen of the {object_name}: what the \
                 gripper holds (a handle?) was out of the cameras' view, and a scene that shows it will not match \
                 this demo's grasp (a camera that sees that side would)",
                reach * 100.0
            ));
        }
        let strip = |mut c: PointCloud| {
            c.normals = None;
            c
        };
        let make = |phase: Phase, a: &PointCloud, b: &PointCloud, t_a: Pose, t_b: Pose| DemoSample {
            episode: format!("{source_hash}-{n}"),
            task: task.clone(),
            source: source.to_owned(),
            source_hash: source_hash.to_owned(),
            step: n as u32,
            phase,
            key: key_for(phase, &object_name, &placement_name),
            object: object_name.clone(),
            placement: placement_name.clone(),
            part_a: strip(a.clone()),
            part_b: strip(b.clone()),
            t_a,
            t_b,
            voxel,
            created_at_ms,
            tool_version: env!("CARGO_PKG_VERSION").to_owned(),
        };
        samples.push(make(
            Phase::Pick,
            &gripper,
            &object,
            step.pick.tcp,
            Pose::identity(),
        ));
        samples.push(make(
            Phase::Preplace,
            &placement,
            &object,
            Pose::identity(),
            step.preplace.tcp * step.pick.tcp.inverse(),
        ));
        samples.push(make(Phase::Place, &placement, &object, Pose::identity(), carry));
    }
    Ok(Demonstration {
        task,
        steps,
        samples,
        warnings,
    })
}

/// Farther than this (metres) from every point seen of the object, the
/// TCP at the pick holds a part no camera saw. Over the benchmarks' demos
/// with three cameras the TCP is within 1.4 cm of the object's points
/// (the fingers close on a seen surface); with the front camera alone,
/// another simulator's mug demos are 4.5-5 cm off, their handle hidden
/// behind the body.
const GRASP_IN_VIEW: f64 = 0.03;

/// Observation `k`'s labelled instances, with each part the robot's hand
/// hides there (absent, or under half the points of its fullest earlier
/// sighting) taken from that sighting, where no step since moved it:
/// `moved[s]` is the instance step `s + 1` moved, after observation `s`.
/// A hand that lingers over the part it released hides what lies beyond
/// it from a camera: with another simulator's front camera alone, 0.5 s
/// after stack-two's first release the hand hid the next block whole, and
/// the demo's second step took the block below for the object.
pub fn with_hidden(
    views: &[std::collections::BTreeMap<u32, PointCloud>],
    k: usize,
    moved: &[u32],
) -> std::collections::BTreeMap<u32, PointCloud> {
    let mut fullest: std::collections::BTreeMap<u32, &PointCloud> = std::collections::BTreeMap::new();
    for (j, earlier) in views.iter().enumerate().take(k) {
        for (id, c) in earlier {
            let moved_since = moved_between(moved, j, k, *id);
            if !moved_since && fullest.get(id).is_none_or(|f| c.len() > f.len()) {
                fullest.insert(*id, c);
            }
        }
    }
    let mut out = views.get(k).cloned().unwrap_or_default();
    for (id, c) in fullest {
        if out.get(&id).is_none_or(|now| 2 * now.len() < c.len()) {
            out.insert(id, c.clone());
        }
    }
    out
}

/// Whether a step from observation `j` up to (not including) `k` moved
/// instance `id` (`moved[s]`: what step `s + 1` moved).
fn moved_between(moved: &[u32], j: usize, k: usize, id: u32) -> bool {
    moved.iter().skip(j).take(k - j).any(|&m| m == id)
}

/// [`with_hidden`] for instances segmented from geometry, whose ids an
/// unmoved instance keeps from step to step (`segment::carry_ids`): an
/// instance of an earlier observation that is absent here, that no step
/// since moved, and whose place nothing here fills (under a fifth of its
/// points with one of this observation's within 1.5 voxels: not merged
/// into another instance, not moved aside) is taken from its latest
/// sighting.
pub fn with_hidden_scene(
    views: &[std::collections::BTreeMap<u32, PointCloud>],
    k: usize,
    moved: &[u32],
    voxel: f64,
) -> std::collections::BTreeMap<u32, PointCloud> {
    use crate::grid::{Grid, points_of};
    let mut out = views.get(k).cloned().unwrap_or_default();
    let now: Vec<_> = out.values().flat_map(points_of).collect();
    let grid = (!now.is_empty()).then(|| Grid::new(&now, 1.5 * voxel));
    for j in (0..k.min(views.len())).rev() {
        for (id, c) in &views[j] {
            if out.contains_key(id) || moved_between(moved, j, k, *id) {
                continue;
            }
            let pts = points_of(c);
            let filled = grid
                .as_ref()
                .map_or(0, |g| pts.iter().filter(|p| g.nearest(&now, p).is_some()).count());
            if !pts.is_empty() && 5 * filled < pts.len() {
                out.insert(*id, c.clone());
            }
        }
    }
    out
}

/// The instances other than the object that touch it in the step's
/// observation and went with it: moved by the gripper's motion `carry`,
/// most of their points land on the scene `after` the release, and most
/// of the places they left are empty there. Colour splits one part where
/// a piece of another colour rests on it (a plug's dark cap on its grey
/// body, a bottle's label above its glass) as it splits a cube from the
/// cube it stands on; only the demo's motion tells the two apart. A stereo
/// rig's depth also breaks a small block in two now and then
/// (policy-dev-stereo without masks: 3 of 30 demo objects).
fn carried_along(
    view: &std::collections::BTreeMap<u32, PointCloud>,
    object_id: u32,
    carry: &Pose,
    after: &After,
    voxel: f64,
) -> Vec<u32> {
    use crate::grid::{Grid, points_of};
    let Some(object) = view.get(&object_id) else {
        return Vec::new();
    };
    let own = points_of(object);
    let touching = Grid::new(&own, 1.5 * voxel);
    let mut out = Vec::new();
    for (&id, c) in view {
        if id == object_id || c.is_empty() {
            continue;
        }
        let pts = points_of(c);
        if !pts.iter().any(|p| touching.nearest(&own, p).is_some()) {
            continue;
        }
        let n = pts.len() as f64;
        let went = pts.iter().filter(|p| after.filled(&(carry * **p))).count() as f64;
        let left = pts.iter().filter(|p| !after.filled(p)).count() as f64;
        if went >= CARRIED_SHARE * n && left >= CARRIED_SHARE * n {
            out.push(id);
        }
    }
    out
}

/// The object's instance split into the points that went with the
/// gripper and those that stayed, where both are a fifth of it or more:
/// without masks a door and its frame, touching along the hinge and the
/// jambs in colours the seam blends, are one instance, and only the
/// demo's motion parts them. A point stayed where, moved by `carry`, it
/// lands nowhere on the scene `after` the release and its own place is
/// still filled there; every other point went with the gripper, those
/// near a hinge (both hold) and those hidden after the place (neither
/// holds) too: what a split must show is a part left where it was.
fn left_behind(object: &PointCloud, carry: &Pose, after: &After) -> Option<(PointCloud, PointCloud)> {
    let (mut went, mut stayed) = (Vec::new(), Vec::new());
    for (i, p) in crate::grid::points_of(object).iter().enumerate() {
        if !after.filled(&(carry * p)) && after.filled(p) {
            stayed.push(i);
        } else {
            went.push(i);
        }
    }
    let least = (LEFT_BEHIND_SHARE * object.len() as f64).max(1.0) as usize;
    (went.len() >= least && stayed.len() >= least).then(|| (object.select(&went), object.select(&stayed)))
}

/// The scene after a release, as the demo's motion is judged on it: built
/// once per step for both judgements.
struct After {
    points: Vec<nalgebra::Point3<f64>>,
    grid: crate::grid::Grid,
}

impl After {
    /// `None` where nothing was seen (a recording that ends at the
    /// release): nothing is judged then.
    fn of(scene: &std::collections::BTreeMap<u32, PointCloud>, voxel: f64) -> Option<After> {
        let points: Vec<_> = scene.values().flat_map(crate::grid::points_of).collect();
        if points.is_empty() {
            return None;
        }
        // Two voxels: a released part settles by a few millimetres.
        let grid = crate::grid::Grid::new(&points, 2.0 * voxel);
        Some(After { points, grid })
    }

    /// Whether the scene has a point near `p`.
    fn filled(&self, p: &nalgebra::Point3<f64>) -> bool {
        self.grid.nearest(&self.points, p).is_some()
    }
}

/// The least share of an instance on each side of a split by motion.
const LEFT_BEHIND_SHARE: f64 = 0.2;

/// The share of a touching piece's points that must have gone with the
/// object, and the share of its places that must be empty after.
const CARRIED_SHARE: f64 = 0.6;

/// The content hash that makes a second ingest of the same recording a
/// no-op: xxh3-64 over the bytes of its files, in order. Not
/// cryptographic (it need not be); fast enough (~10 GB/s) that hashing a
/// multi-gigabyte session costs less than reading it.
pub fn content_hash<'a>(parts: impl IntoIterator<Item = &'a [u8]>) -> String {
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    for p in parts {
        h.update(p);
    }
    format!("{:016x}", h.digest())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// A box of points on a 4 mm grid, filled.
    fn solid(lo: [f32; 3], hi: [f32; 3]) -> PointCloud {
        let mut pts = Vec::new();
        let n = |k: usize| ((hi[k] - lo[k]) / 0.004).round() as i32;
        for i in 0..=n(0) {
            for j in 0..=n(1) {
                for k in 0..=n(2) {
                    pts.push([
                        lo[0] + i as f32 * 0.004,
                        lo[1] + j as f32 * 0.004,
                        lo[2] + k as f32 * 0.004,
                    ]);
                }
            }
        }
        PointCloud::from_points(pts)
    }

    /// A cap (the object, nearest the grasp) on a body: carried 20 cm
    /// together, the body went along; the cap lifted off alone left the
    /// body behind; a piece apart from the object is not asked about.
    #[test]
    fn a_piece_that_moved_with_the_object_went_along_and_its_support_did_not() {
        let carry = Pose::translation(0.2, 0.0, 0.0);
        let body = solid([0.0, 0.0, 0.0], [0.05, 0.04, 0.028]);
        let cap = solid([0.015, 0.01, 0.032], [0.035, 0.03, 0.044]);
        let far = solid([0.0, 0.15, 0.0], [0.03, 0.18, 0.03]);
        let view: BTreeMap<u32, PointCloud> = [(1, cap.clone()), (2, body.clone()), (3, far.clone())].into();
        let moved: BTreeMap<u32, PointCloud> = [
            (7, cap.transformed(&carry)),
            (8, body.transformed(&carry)),
            (9, far.transformed(&carry)),
        ]
        .into();
        let after = |scene: &BTreeMap<u32, PointCloud>| After::of(scene, 0.004).expect("a scene");
        assert_eq!(carried_along(&view, 1, &carry, &after(&moved), 0.004), vec![2]);
        let lifted: BTreeMap<u32, PointCloud> = [(7, cap.transformed(&carry)), (8, body), (9, far)].into();
        assert!(carried_along(&view, 1, &carry, &after(&lifted), 0.004).is_empty());
        // Nothing seen after the release: nothing is judged.
        assert!(After::of(&BTreeMap::new(), 0.004).is_none());
    }

    /// One instance, a door closed in its frame: swung 70° about its
    /// hinge, every door point went and most of the far jamb's stayed (the
    /// hinge jamb's points at the axis turn onto itself and go with the
    /// door). A block
    /// carried whole is not split.
    #[test]
    fn a_door_swung_open_leaves_its_frame_behind() {
        let door = solid([0.004, 0.0, 0.0], [0.2, 0.008, 0.2]);
        let near = solid([-0.02, -0.02, 0.0], [-0.004, 0.03, 0.24]);
        let far = solid([0.204, -0.02, 0.0], [0.22, 0.03, 0.24]);
        let mut both = door.clone();
        both.extend(&near);
        both.extend(&far);
        let swing = Pose::rotation(nalgebra::Vector3::z() * 70f64.to_radians());
        let after: BTreeMap<u32, PointCloud> =
            [(1, door.transformed(&swing)), (2, near.clone()), (3, far.clone())].into();
        let (went, stayed) =
            left_behind(&both, &swing, &After::of(&after, 0.004).expect("a scene")).expect("split");
        let count =
            |c: &PointCloud, lo: f32, hi: f32| c.points.iter().filter(|p| p[0] > lo && p[0] < hi).count();
        assert_eq!(count(&went, 0.002, 0.202), door.len());
        // Less the few the swing lays onto the opened door's edge.
        assert!(count(&stayed, 0.202, 0.3) * 10 >= far.len() * 8);
        assert_eq!(count(&stayed, 0.002, 0.202), 0);
        // The hinge jamb's points within a voxel of the axis turn onto the
        // jamb itself: they went with the door.
        let at_axis = |c: &PointCloud| {
            c.points
                .iter()
                .filter(|p| p[0] < 0.0 && p[0].hypot(p[1]) < 0.004)
                .count()
        };
        assert!(at_axis(&near) > 0 && at_axis(&went) == at_axis(&near));
        let lift = Pose::translation(0.0, 0.3, 0.0);
        let block = solid([0.0, 0.0, 0.0], [0.03, 0.03, 0.03]);
        let gone: BTreeMap<u32, PointCloud> = [(1, block.transformed(&lift))].into();
        assert!(left_behind(&block, &lift, &After::of(&gone, 0.004).expect("a scene")).is_none());
    }

    /// Observation 1 after step 1 moved part 1: part 2, hidden whole by the
    /// hand, and part 3, down to a third of its points, come from
    /// observation 0; part 4, seen at half its points, stays as seen; part
    /// 1 moved, so its earlier cloud is never used, though it is hidden now.
    #[test]
    fn a_part_the_hand_hides_comes_from_its_last_sighting_unless_a_step_moved_it() {
        let part =
            |x: f32, n: usize| PointCloud::from_points((0..n).map(|i| [x, i as f32 * 0.004, 0.0]).collect());
        let start: BTreeMap<u32, PointCloud> = [
            (1, part(0.0, 30)),
            (2, part(0.1, 30)),
            (3, part(0.2, 30)),
            (4, part(0.3, 30)),
        ]
        .into();
        let after: BTreeMap<u32, PointCloud> = [(3, part(0.2, 10)), (4, part(0.3, 15))].into();
        let views = [start.clone(), after.clone()];
        let seen = with_hidden(&views, 1, &[1]);
        // Of two earlier sightings the fuller counts: part 3 at 10 points
        // against 25 and then 30.
        let mut fuller = start.clone();
        fuller.insert(3, part(0.2, 25));
        let three = with_hidden(&[fuller, start.clone(), after.clone()], 2, &[u32::MAX, u32::MAX]);
        assert_eq!(three[&3], start[&3]);
        assert!(
            !seen.contains_key(&1),
            "a moved part came back from before it moved"
        );
        assert_eq!(seen[&2], start[&2]);
        assert_eq!(seen[&3], start[&3]);
        assert_eq!(seen[&4], after[&4]);
        // Where step 1 moved nothing the earlier sightings hold for part 1 too.
        assert_eq!(with_hidden(&views, 1, &[u32::MAX])[&1], start[&1]);
        assert_eq!(with_hidden(&views, 0, &[]), start);
    }

    /// Without labels: an instance hidden whole comes back from before; one
    /// whose place another instance now fills (merged into it) does not,
    /// nor one a step moved.
    #[test]
    fn a_hidden_instance_comes_back_only_where_nothing_fills_its_place() {
        let start: BTreeMap<u32, PointCloud> = [
            (1, solid([0.0, 0.0, 0.0], [0.02, 0.02, 0.02])),
            (2, solid([0.1, 0.0, 0.0], [0.12, 0.02, 0.02])),
            (3, solid([0.2, 0.0, 0.0], [0.22, 0.02, 0.02])),
        ]
        .into();
        // Instance 3 is now part of a larger instance 9 where it stood.
        let after: BTreeMap<u32, PointCloud> = [(9, solid([0.2, 0.0, 0.0], [0.22, 0.02, 0.05]))].into();
        let views = [start.clone(), after];
        let seen = with_hidden_scene(&views, 1, &[1], 0.004);
        assert!(!seen.contains_key(&1), "a moved instance came back");
        assert_eq!(seen.get(&2), Some(&start[&2]), "the hidden instance");
        assert!(
            !seen.contains_key(&3),
            "a merged instance came back beside what it merged into"
        );
    }
}
