//! One inferred episode as a stretch of the `tick` timeline: each
//! (step, phase) gets a tick, and the entities under `world/` always show
//! the current one, so scrubbing walks through the batch. The `episode`
//! and `step` timelines jump to an episode or step directly.

use mp_library::{DemoSample, PointCloud, Pose};
use rerun::RecordingStream;

use crate::sink::VizError;
use crate::{PART_A, PART_B};

/// What to draw for one log.
pub struct EpisodeView<'a> {
    /// The log's path as given.
    pub name: &'a str,
    pub task: &'a str,
    pub steps: Vec<StepView<'a>>,
    /// Why the whole log failed, if it did.
    pub error: Option<&'a str>,
    pub warnings: &'a [String],
}

pub struct StepView<'a> {
    pub step: u32,
    /// (label, world-frame cloud) of the observed object and placement.
    pub object: Option<(&'a str, &'a PointCloud)>,
    pub placement: Option<(&'a str, &'a PointCloud)>,
    pub phases: Vec<PhaseView<'a>>,
}

pub struct PhaseView<'a> {
    pub phase: mp_library::Phase,
    pub key: &'a str,
    /// The chosen demo sample (its parts are drawn in goal configuration).
    pub demo: Option<&'a DemoSample>,
    /// Registrations of the observed placement (or the gripper at pick)
    /// and the object onto the demo's goal configuration.
    pub t_a: Option<Pose>,
    pub t_b: Option<Pose>,
    /// Predicted and expert TCP poses, world frame.
    pub tcp: Option<Pose>,
    pub expert: Option<Pose>,
    pub fitness: f64,
    /// (demo id, mean fitness) of every demo tried.
    pub candidates: Vec<(&'a str, f64)>,
    /// Why there is no pose, if there is none.
    pub message: Option<&'a str>,
}

/// Radius of drawn points: a third of the 4 mm voxel, so neighbours do not merge.
const RADIUS: f32 = 0.0015;

fn rerr(what: &str) -> impl FnOnce(rerun::RecordingStreamError) -> VizError + '_ {
    move |source| VizError::Rerun {
        what: what.to_owned(),
        source,
    }
}

pub(crate) fn points(cloud: &PointCloud, tint: Option<[u8; 3]>) -> rerun::Points3D {
    let p = rerun::Points3D::new(cloud.points.iter().copied()).with_radii([RADIUS]);
    match (tint, &cloud.colors) {
        (Some(t), _) => p.with_colors([rerun::Color::from_rgb(t[0], t[1], t[2])]),
        (None, Some(c)) => p.with_colors(c.iter().map(|c| rerun::Color::from_rgb(c[0], c[1], c[2]))),
        (None, None) => p,
    }
}

pub(crate) fn transform(p: &Pose) -> rerun::Transform3D {
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    rerun::Transform3D::from_translation_rotation(
        [t.x as f32, t.y as f32, t.z as f32],
        rerun::Quaternion::from_xyzw([q.i as f32, q.j as f32, q.k as f32, q.w as f32]),
    )
}

/// Logs a TCP pose as a transform with axes and, under it, the gripper model.
fn log_tcp(
    rec: &RecordingStream,
    path: &str,
    pose: Option<&Pose>,
    gripper: Option<&PointCloud>,
) -> Result<(), VizError> {
    let Some(pose) = pose else {
        return rec.log(path, &rerun::Clear::recursive()).map_err(rerr(path));
    };
    rec.log(path, &transform(pose)).map_err(rerr(path))?;
    rec.log(path, &rerun::TransformAxes3D::new(0.05))
        .map_err(rerr(path))?;
    if let Some(g) = gripper {
        let child = format!("{path}/gripper");
        rec.log(child.as_str(), &points(g, None)).map_err(rerr(&child))?;
    }
    Ok(())
}

fn log_cloud(
    rec: &RecordingStream,
    path: &str,
    cloud: Option<&PointCloud>,
    tint: Option<[u8; 3]>,
) -> Result<(), VizError> {
    match cloud {
        Some(c) => rec.log(path, &points(c, tint)),
        None => rec.log(path, &rerun::Clear::flat()),
    }
    .map_err(rerr(path))
}

/// Logs one episode from `tick` on; returns the next free tick.
/// `gripper` is the gripper model in its TCP frame, drawn at every pose.
pub fn log_episode(
    rec: &RecordingStream,
    index: usize,
    ep: &EpisodeView,
    gripper: Option<&PointCloud>,
    mut tick: i64,
) -> Result<i64, VizError> {
    let text = |level: &str, msg: String| rerun::TextLog::new(msg).with_level(level);
    rec.set_time_sequence("tick", tick);
    rec.set_time_sequence("episode", index as i64);
    if let Some(e) = ep.error {
        rec.log("log", &text("ERROR", format!("{}: {e}", ep.name)))
            .map_err(rerr("log"))?;
        return Ok(tick + 1);
    }
    for w in ep.warnings {
        rec.log("log", &text("WARN", format!("{}: {w}", ep.name)))
            .map_err(rerr("log"))?;
    }
    for s in &ep.steps {
        for ph in &s.phases {
            rec.set_time_sequence("tick", tick);
            rec.set_time_sequence("episode", index as i64);
            rec.set_time_sequence("step", s.step as i64);
            tick += 1;
            log_cloud(rec, "world/scene/object", s.object.map(|o| o.1), None)?;
            log_cloud(rec, "world/scene/placement", s.placement.map(|o| o.1), None)?;
            let phase = ph.phase;
            log_tcp(rec, &format!("world/predicted/{phase}"), ph.tcp.as_ref(), gripper)?;
            log_tcp(rec, &format!("world/expert/{phase}"), ph.expert.as_ref(), None)?;
            // The match: the demo's parts in goal configuration, told apart
            // by tint, and the observed parts moved onto them.
            let (da, db) = match ph.demo {
                Some(d) => (
                    Some(d.part_a.transformed(&d.t_a)),
                    Some(d.part_b.transformed(&d.t_b)),
                ),
                None => (None, None),
            };
            log_cloud(rec, "world/match/demo_a", da.as_ref(), Some(PART_A))?;
            log_cloud(rec, "world/match/demo_b", db.as_ref(), Some(PART_B))?;
            let oa = match (phase, ph.t_a, s.placement) {
                (mp_library::Phase::Pick, _, _) => None,
                (_, Some(t), Some((_, c))) => Some(c.transformed(&t)),
                _ => None,
            };
            let ob = match (ph.t_b, s.object) {
                (Some(t), Some((_, c))) => Some(c.transformed(&t)),
                _ => None,
            };
            log_cloud(rec, "world/match/observed_a", oa.as_ref(), None)?;
            log_cloud(rec, "world/match/observed_b", ob.as_ref(), None)?;
            let fpath = format!("fitness/{phase}");
            rec.log(fpath.as_str(), &rerun::Scalars::new([ph.fitness]))
                .map_err(rerr(&fpath))?;
            let cpath = format!("candidates/{phase}");
            let scores: Vec<f64> = ph.candidates.iter().map(|c| c.1).collect();
            rec.log(cpath.as_str(), &rerun::BarChart::new(scores.as_slice()))
                .map_err(rerr(&cpath))?;
            let head = format!("{} step {} {phase} ({})", ep.name, s.step, ph.key);
            let line = match (ph.tcp, ph.message) {
                (Some(t), _) => {
                    let v = t.translation.vector;
                    let err = ph.expert.map(|e| mp_library::pose::pose_error(&e, &t));
                    let demo = ph.demo.map_or("?", |d| d.episode.as_str());
                    text(
                        "INFO",
                        format!(
                            "{head}: demo {demo} of {}, fitness {:.3}, TCP ({:+.3}, {:+.3}, {:+.3}){}",
                            ph.candidates.len(),
                            ph.fitness,
                            v.x,
                            v.y,
                            v.z,
                            err.map_or(String::new(), |(te, re)| format!(
                                ", error {:.1} mm {:.1}°",
                                te * 1e3,
                                re
                            ))
                        ),
                    )
                }
                (None, m) => text("WARN", format!("{head}: {}", m.unwrap_or("no action"))),
            };
            rec.log("log", &line).map_err(rerr("log"))?;
        }
    }
    Ok(tick)
}
