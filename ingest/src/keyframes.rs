//! Keyframes: the pick, preplace and place moments of each step, from the
//! recording's annotations or discovered from the gripper and the TCP.
//!
//! Discovery follows the contract: pick where the finger opening falls
//! through the closed threshold, place where it rises back, preplace at the
//! last pause of the TCP before the place that is at least a few
//! centimetres from the place pose (or, without a pause, the last pose a
//! fixed distance back along the approach).

use mp_library::Pose;

use crate::messages::Nanos;
use crate::profile::Profile;
use crate::session::Session;
use crate::tf::TfError;

pub use mp_library::Phase;

#[derive(Clone, Debug)]
pub struct Keyframe {
    pub phase: Phase,
    pub time: Nanos,
    /// TCP pose in the world frame at `time`.
    pub tcp: Pose,
}

#[derive(Clone, Debug)]
pub struct Step {
    pub pick: Keyframe,
    pub preplace: Keyframe,
    pub place: Keyframe,
}

#[derive(Debug, thiserror::Error)]
pub enum KeyframeError {
    #[error("{topic}: no joint named in gripper_joints (or containing 'finger'); joints seen: {seen}")]
    NoGripperJoints { topic: String, seen: String },
    #[error("{topic}: the gripper opening never changes (stays at {0:.4} m), so no pick or place can be found", .value)]
    GripperStill { topic: String, value: f64 },
    #[error("no complete pick → place step in the recording (picks at {picks:?} s, places at {places:?} s)")]
    NoStep { picks: Vec<f64>, places: Vec<f64> },
    #[error("TCP pose at a keyframe: {0}")]
    Tf(#[from] TfError),
    #[error("{topic}: keyframe annotations {got:?} do not form pick/preplace/place triples")]
    BadAnnotations { topic: String, got: Vec<String> },
}

/// Where the keyframes came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    Annotated,
    Discovered,
}

/// TCP speed below which the TCP counts as paused, m/s.
const PAUSE_SPEED: f64 = 0.02;
/// A preplace must be at least this far from the place pose, m.
const PREPLACE_MIN_DISTANCE: f64 = 0.03;
/// Without a pause: the last pose this far back along the approach, m.
const APPROACH_BACK: f64 = 0.08;

fn tcp(session: &Session, profile: &Profile, t: Nanos) -> Result<Pose, TfError> {
    session.tf.lookup(profile.world(), profile.gripper(), t)
}

/// The keyframes of every step, and where they came from.
pub fn keyframes(session: &Session, profile: &Profile) -> Result<(Vec<Step>, Origin), KeyframeError> {
    if !session.annotations.is_empty() {
        return annotated(session, profile).map(|s| (s, Origin::Annotated));
    }
    discovered(session, profile).map(|s| (s, Origin::Discovered))
}

fn annotated(session: &Session, profile: &Profile) -> Result<Vec<Step>, KeyframeError> {
    let mut steps = Vec::new();
    let mut cur: [Option<Nanos>; 3] = [None; 3];
    let bad = || KeyframeError::BadAnnotations {
        topic: profile.keyframes().to_owned(),
        got: session.annotations.iter().map(|a| a.1.clone()).collect(),
    };
    for (t, name) in &session.annotations {
        match Phase::parse(name) {
            Some(Phase::Pick) => cur = [Some(*t), None, None],
            Some(Phase::Preplace) => cur[1] = Some(*t),
            Some(Phase::Place) => {
                let (Some(a), Some(b)) = (cur[0], cur[1]) else {
                    return Err(bad());
                };
                let kf = |phase, t| -> Result<Keyframe, KeyframeError> {
                    Ok(Keyframe {
                        phase,
                        time: t,
                        tcp: tcp(session, profile, t)?,
                    })
                };
                steps.push(Step {
                    pick: kf(Phase::Pick, a)?,
                    preplace: kf(Phase::Preplace, b)?,
                    place: kf(Phase::Place, *t)?,
                });
                cur = [None; 3];
            }
            _ => {}
        }
    }
    if steps.is_empty() {
        return Err(bad());
    }
    Ok(steps)
}

/// The finger opening over time: the sum of the gripper joints' positions.
pub fn opening(session: &Session, profile: &Profile) -> Result<Vec<(Nanos, f64)>, KeyframeError> {
    let field = profile
        .gripper_topic
        .as_ref()
        .map(|_| profile.gripper_field.as_deref().unwrap_or("position"));
    let wanted = |name: &str| match (&profile.gripper_joints, field) {
        (_, Some(f)) => name == f,
        (Some(list), None) => list.iter().any(|j| j == name),
        (None, None) => name.to_lowercase().contains("finger"),
    };
    let series: Vec<(Nanos, f64)> = session
        .joints
        .iter()
        .filter_map(|j| {
            let mut any = false;
            let mut sum = 0.0;
            for (n, p) in j.names.iter().zip(&j.positions) {
                if wanted(n) {
                    any = true;
                    sum += p;
                }
            }
            any.then_some((j.stamp, sum))
        })
        .collect();
    if series.is_empty() {
        let mut seen: Vec<String> = session
            .joints
            .iter()
            .flat_map(|j| j.names.iter().cloned())
            .collect();
        seen.sort();
        seen.dedup();
        return Err(KeyframeError::NoGripperJoints {
            topic: profile
                .gripper_topic
                .clone()
                .unwrap_or_else(|| profile.joint_states().to_owned()),
            seen: if seen.is_empty() {
                "none".into()
            } else {
                seen.join(", ")
            },
        });
    }
    Ok(series)
}

fn crossing(a: (Nanos, f64), b: (Nanos, f64), thr: f64) -> Nanos {
    let u = ((thr - a.1) / (b.1 - a.1)).clamp(0.0, 1.0);
    a.0 + ((b.0 - a.0) as f64 * u).round() as Nanos
}

fn discovered(session: &Session, profile: &Profile) -> Result<Vec<Step>, KeyframeError> {
    let open = opening(session, profile)?;
    let (lo, hi) = open.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
        (l.min(p.1), h.max(p.1))
    });
    if hi - lo < 1e-4 && profile.closed_below.is_none() {
        return Err(KeyframeError::GripperStill {
            topic: profile
                .gripper_topic
                .clone()
                .unwrap_or_else(|| profile.joint_states().to_owned()),
            value: lo,
        });
    }
    let thr = profile.closed_below.unwrap_or(0.5 * (lo + hi));
    let (mut picks, mut places) = (Vec::new(), Vec::new());
    for w in open.windows(2) {
        let (a, b) = (w[0], w[1]);
        if a.1 >= thr && b.1 < thr {
            picks.push(crossing(a, b, thr));
        } else if a.1 < thr && b.1 >= thr {
            places.push(crossing(a, b, thr));
        }
    }
    let mut steps = Vec::new();
    for &p in &picks {
        let Some(&q) = places.iter().find(|&&q| q > p) else {
            continue;
        };
        // A later pick before this place supersedes this one (a regrasp).
        if picks.iter().any(|&p2| p2 > p && p2 < q) {
            continue;
        }
        let place_pose = tcp(session, profile, q)?;
        let pre = preplace_time(session, profile, &open, p, q, &place_pose)?;
        steps.push(Step {
            pick: Keyframe {
                phase: Phase::Pick,
                time: p,
                tcp: tcp(session, profile, p)?,
            },
            preplace: Keyframe {
                phase: Phase::Preplace,
                time: pre,
                tcp: tcp(session, profile, pre)?,
            },
            place: Keyframe {
                phase: Phase::Place,
                time: q,
                tcp: place_pose,
            },
        });
    }
    if steps.is_empty() {
        return Err(KeyframeError::NoStep {
            picks: picks.iter().map(|&t| session.rel(t)).collect(),
            places: places.iter().map(|&t| session.rel(t)).collect(),
        });
    }
    Ok(steps)
}

fn preplace_time(
    session: &Session,
    profile: &Profile,
    open: &[(Nanos, f64)],
    pick: Nanos,
    place: Nanos,
    place_pose: &Pose,
) -> Result<Nanos, KeyframeError> {
    // TCP positions at the joint-state stamps between pick and place.
    let mut track: Vec<(Nanos, nalgebra::Vector3<f64>)> = Vec::new();
    for &(t, _) in open.iter().filter(|(t, _)| *t > pick && *t < place) {
        if let Ok(p) = tcp(session, profile, t) {
            track.push((t, p.translation.vector));
        }
    }
    let far =
        |p: &nalgebra::Vector3<f64>| (p - place_pose.translation.vector).norm() >= PREPLACE_MIN_DISTANCE;
    // Pause intervals: runs of consecutive samples slower than PAUSE_SPEED.
    let mut best: Option<(Nanos, Nanos)> = None;
    let mut run: Option<(Nanos, Nanos)> = None;
    for w in track.windows(2) {
        let dt = (w[1].0 - w[0].0) as f64 * 1e-9;
        let slow = dt > 0.0 && (w[1].1 - w[0].1).norm() / dt < PAUSE_SPEED && far(&w[0].1) && far(&w[1].1);
        if slow {
            run = Some(run.map_or((w[0].0, w[1].0), |r| (r.0, w[1].0)));
        } else if let Some(r) = run.take() {
            best = Some(r);
        }
    }
    if let Some(r) = run {
        best = Some(r);
    }
    if let Some((a, b)) = best {
        return Ok(a + (b - a) / 2);
    }
    // No pause: the last pose at least APPROACH_BACK from the place pose.
    let back = track
        .iter()
        .rev()
        .find(|(_, p)| (p - place_pose.translation.vector).norm() >= APPROACH_BACK)
        .map(|x| x.0);
    Ok(back.unwrap_or(pick + (place - pick) / 2))
}
