//! The scripted expert: a floating two-finger gripper that, for each step,
//! approaches the object, grasps it, carries it to the preplace pose (or
//! turns it about the step's hinge), places it and backs off. The script
//! is a list of timed segments; [`Script::state`] reads the gripper and
//! every part off it at any time, and the keyframes it passes are the
//! truth the sidecar records.

use std::collections::BTreeMap;

use mp_library::{Phase, Pose};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::scene::t;
use crate::tasks::Task;
use crate::truth::{KeyframeTruth, StepTruth, rows};

/// Gripper openings (m): open, and closed on a part.
pub(crate) const OPEN: f64 = 0.08;
const HOLD: f64 = 0.02;

fn smooth(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

fn interpolate(a: &Pose, b: &Pose, s: f64) -> Pose {
    let s = smooth(s);
    let tr = a.translation.vector.lerp(&b.translation.vector, s);
    Pose::from_parts(Translation3::from(tr), a.rotation.slerp(&b.rotation, s))
}

/// What moves during the episode.
enum Motion {
    /// TCP from one pose to another.
    Move(Pose, Pose),
    /// The held object turns about the step's hinge from one angle share
    /// to another (0 = start, 1 = goal).
    Turn(f64, f64),
    Hold(Pose),
}

struct Segment {
    start: f64,
    duration: f64,
    motion: Motion,
    opening: (f64, f64),
    carrying: Option<(usize, usize)>,
}

/// The expert's plan for one episode.
pub(crate) struct Script {
    home: Pose,
    segs: Vec<Segment>,
    /// Per step: object, placement and the keyframes' times and TCP poses.
    pub steps: Vec<StepTruth>,
    /// Seconds, start to finish.
    pub duration: f64,
}

impl Script {
    /// The script for `task` from the parts' initial poses, holding still
    /// `hold` extra seconds at the start and the end.
    pub(crate) fn plan(task: &Task, poses: &[Pose], hold: f64) -> Script {
        let home = t(0.0, 0.0, 0.42)
            * Pose::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
            );
        let mut segs: Vec<Segment> = Vec::new();
        let mut clock = 0.0;
        let mut tcp = home;
        let push = |segs: &mut Vec<Segment>,
                    clock: &mut f64,
                    duration: f64,
                    motion: Motion,
                    opening: (f64, f64),
                    carrying| {
            segs.push(Segment {
                start: *clock,
                duration,
                motion,
                opening,
                carrying,
            });
            *clock += duration;
        };
        push(
            &mut segs,
            &mut clock,
            0.5 + hold.max(0.0),
            Motion::Hold(tcp),
            (OPEN, OPEN),
            None,
        );
        let mut step_truth = Vec::new();
        let mut object_poses = poses.to_vec();
        for (si, step) in task.steps.iter().enumerate() {
            let (oi, pi) = part_indices(task, step);
            let pick = object_poses[oi] * step.grasp;
            let goal_obj = object_poses[pi] * step.goal;
            let place = goal_obj * step.grasp;
            let back = t(0.0, 0.0, -0.1);
            let mut kf = BTreeMap::new();
            push(
                &mut segs,
                &mut clock,
                1.5,
                Motion::Move(tcp, pick * back),
                (OPEN, OPEN),
                None,
            );
            push(
                &mut segs,
                &mut clock,
                1.0,
                Motion::Move(pick * back, pick),
                (OPEN, OPEN),
                None,
            );
            push(&mut segs, &mut clock, 0.3, Motion::Hold(pick), (OPEN, OPEN), None);
            kf.insert(
                Phase::Pick.name().to_owned(),
                KeyframeTruth {
                    time: clock + 0.3,
                    tcp_world: rows(&pick),
                },
            );
            push(&mut segs, &mut clock, 0.6, Motion::Hold(pick), (OPEN, HOLD), None);
            let carry = Some((oi, si));
            // To the preplace pose (turning about the hinge, or lifting and
            // flying), a pause there (the preplace keyframe), then the final
            // approach to the place pose.
            let (preplace, final_motion, final_duration) = if step.hinge.is_some() {
                let preplace = hinge_tcp(task, si, &object_poses, 0.8);
                push(
                    &mut segs,
                    &mut clock,
                    2.0,
                    Motion::Turn(0.0, 0.8),
                    (HOLD, HOLD),
                    carry,
                );
                (preplace, Motion::Turn(0.8, 1.0), 0.8)
            } else {
                let lift = t(0.0, 0.0, 0.12) * pick;
                let preplace = t(0.0, 0.0, 0.08) * place;
                push(
                    &mut segs,
                    &mut clock,
                    1.0,
                    Motion::Move(pick, lift),
                    (HOLD, HOLD),
                    carry,
                );
                push(
                    &mut segs,
                    &mut clock,
                    1.5,
                    Motion::Move(lift, preplace),
                    (HOLD, HOLD),
                    carry,
                );
                (preplace, Motion::Move(preplace, place), 1.0)
            };
            push(
                &mut segs,
                &mut clock,
                0.6,
                Motion::Hold(preplace),
                (HOLD, HOLD),
                carry,
            );
            kf.insert(
                Phase::Preplace.name().to_owned(),
                KeyframeTruth {
                    time: clock - 0.3,
                    tcp_world: rows(&preplace),
                },
            );
            push(
                &mut segs,
                &mut clock,
                final_duration,
                final_motion,
                (HOLD, HOLD),
                carry,
            );
            kf.insert(
                Phase::Place.name().to_owned(),
                KeyframeTruth {
                    time: clock + 0.3,
                    tcp_world: rows(&place),
                },
            );
            push(
                &mut segs,
                &mut clock,
                0.6,
                Motion::Hold(place),
                (HOLD, OPEN),
                None,
            );
            push(
                &mut segs,
                &mut clock,
                0.8,
                Motion::Move(place, place * back),
                (OPEN, OPEN),
                None,
            );
            tcp = place * back;
            object_poses[oi] = goal_obj;
            step_truth.push(StepTruth {
                step: si + 1,
                object: step.object.into(),
                placement: step.placement.into(),
                keyframes: kf,
            });
        }
        push(
            &mut segs,
            &mut clock,
            0.5 + hold.max(0.0),
            Motion::Hold(tcp),
            (OPEN, OPEN),
            None,
        );
        Script {
            home,
            segs,
            steps: step_truth,
            duration: clock,
        }
    }

    /// State at time `s`: TCP pose, opening, and every part's pose.
    pub(crate) fn state(&self, task: &Task, poses: &[Pose], s: f64) -> (Pose, f64, Vec<Pose>) {
        let mut parts = poses.to_vec();
        let mut tcp = self.home;
        let mut opening = OPEN;
        for seg in &self.segs {
            let u = ((s - seg.start) / seg.duration).clamp(0.0, 1.0);
            if s < seg.start {
                break;
            }
            opening = seg.opening.0 + (seg.opening.1 - seg.opening.0) * u;
            tcp = match &seg.motion {
                Motion::Move(a, b) => interpolate(a, b, u),
                Motion::Hold(p) => *p,
                Motion::Turn(a, b) => {
                    let (_, si) = seg.carrying.unwrap_or((0, 0));
                    hinge_tcp(task, si, &parts_at_step(task, poses, si), a + (b - a) * smooth(u))
                }
            };
            if let Some((oi, si)) = seg.carrying {
                parts[oi] = tcp * task.steps[si].grasp.inverse();
            }
        }
        // Objects released earlier stay at their goals.
        let mut settled = poses.to_vec();
        for (si, step) in task.steps.iter().enumerate() {
            let (oi, pi) = part_indices(task, step);
            // Released when the gripper starts opening, 0.3 s before the
            // place keyframe (the midpoint of the opening).
            let release = self.steps[si].keyframes[Phase::Place.name()].time - 0.3;
            if s >= release - 1e-9 {
                settled[oi] = settled[pi] * step.goal;
            }
        }
        for (i, p) in parts.iter_mut().enumerate() {
            let carried = self.segs.iter().any(|seg| {
                seg.carrying.map(|c| c.0) == Some(i) && s >= seg.start && s <= seg.start + seg.duration
            });
            if !carried {
                *p = settled[i];
            }
        }
        (tcp, opening, parts)
    }
}

/// The indices of a step's object and placement among the task's parts.
fn part_indices(task: &Task, step: &crate::tasks::Step) -> (usize, usize) {
    let find = |name: &str| task.parts.iter().position(|p| p.name == name).unwrap_or(0);
    (find(step.object), find(step.placement))
}

/// The parts' poses at the start of step `si` (earlier steps' objects at
/// their goals).
fn parts_at_step(task: &Task, initial: &[Pose], si: usize) -> Vec<Pose> {
    let mut p = initial.to_vec();
    for step in &task.steps[..si] {
        let (oi, pi) = part_indices(task, step);
        p[oi] = p[pi] * step.goal;
    }
    p
}

/// TCP pose when the hinged object of step `si` has turned share `s` of the
/// way from its start to its goal.
fn hinge_tcp(task: &Task, si: usize, parts: &[Pose], s: f64) -> Pose {
    let step = &task.steps[si];
    let (oi, pi) = part_indices(task, step);
    let start = parts[pi].inverse() * parts[oi];
    let goal = step.goal;
    let (origin, axis) = step.hinge.unwrap_or(([0.0; 3], [0.0, 0.0, 1.0]));
    let delta = start.inverse() * goal;
    let angle = delta.rotation.angle()
        * delta
            .rotation
            .axis()
            .map_or(1.0, |a| a.dot(&Vector3::from(axis)).signum());
    let turn = Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), angle * s),
    );
    let o = t(origin[0], origin[1], origin[2]);
    parts[pi] * start * o * turn * o.inverse() * step.grasp
}
