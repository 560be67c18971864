//! One inferred episode as a stretch of the `tick` timeline: each
//! (step, phase) gets a tick, and the entities under `world/` always show
//! the current one, so scrubbing walks through the batch. The `episode`
//! and `step` timelines jump to an episode or step directly.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use mp_library::{DemoSample, PointCloud, Pose};
use rerun::RecordingStream;

use crate::camera::{CameraView, log_cameras, log_labels};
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
    /// The recording's instance ids and names (the masks' legend).
    pub labels: Option<&'a BTreeMap<u32, String>>,
}

pub struct StepView<'a> {
    pub step: u32,
    /// (label, world-frame cloud) of the observed object and placement.
    pub object: Option<(&'a str, &'a PointCloud)>,
    pub placement: Option<(&'a str, &'a PointCloud)>,
    pub phases: Vec<PhaseView<'a>>,
    /// What each camera saw at the step's observation.
    pub cameras: Vec<CameraView<'a>>,
    /// For a scene without masks: its instances, the plane's and the
    /// gripper's removed points, and which instances were chosen.
    pub segmented: Option<Segmented<'a>>,
}

pub struct Segmented<'a> {
    pub instances: &'a BTreeMap<u32, PointCloud>,
    pub table: &'a PointCloud,
    pub gripper: &'a PointCloud,
    /// Object id, placement id, margin.
    pub choice: Option<(u32, u32, f64)>,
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
    /// Every demo tried.
    pub candidates: Vec<CandidateView<'a>>,
    /// Why there is no pose, if there is none.
    pub message: Option<&'a str>,
}

/// One demo the policy registered for a key.
pub struct CandidateView<'a> {
    pub demo: &'a str,
    /// Mean fitness of the two parts.
    pub fitness: f64,
    /// The ranking cost the demo was chosen on, metres (lower wins).
    pub cost: f64,
}

/// The predicted gripper's colour, named so in labels and the log.
pub const PREDICTED: [u8; 3] = [255, 140, 0];
/// The expert's gripper's colour.
pub const EXPERT: [u8; 3] = [40, 190, 90];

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

/// Logs a TCP pose as a transform with short axes and the gripper's
/// outline in `color`, labelled.
fn log_tcp(
    rec: &RecordingStream,
    path: &str,
    pose: Option<&Pose>,
    outline: &[Vec<[f32; 3]>],
    color: [u8; 3],
    label: &str,
) -> Result<(), VizError> {
    let Some(pose) = pose else {
        return rec.log(path, &rerun::Clear::recursive()).map_err(rerr(path));
    };
    rec.log(path, &transform(pose)).map_err(rerr(path))?;
    rec.log(path, &rerun::TransformAxes3D::new(0.02))
        .map_err(rerr(path))?;
    let child = format!("{path}/gripper");
    rec.log(
        child.as_str(),
        &rerun::LineStrips3D::new(outline.iter().map(|s| s.iter().copied()))
            .with_colors([rerun::Color::from_rgb(color[0], color[1], color[2])])
            .with_radii([0.0015])
            .with_labels([label])
            .with_show_labels(true),
    )
    .map_err(rerr(&child))?;
    Ok(())
}

/// The step's candidates as a table per phase, best first, the winner
/// starred: it reads alike at one demo and at ten.
fn candidates_table(file: &str, step: &StepView) -> String {
    let mut md = format!("### {file}, step {}\n", step.step);
    for ph in &step.phases {
        let chosen = ph.demo.map(|d| d.episode.as_str());
        let _ = write!(
            md,
            "\n**{}** ({}): {} demo(s) tried\n\n| | demo | cost (mm) | fitness |\n|---|---|---|---|\n",
            ph.phase,
            ph.key,
            ph.candidates.len()
        );
        let mut order: Vec<&CandidateView> = ph.candidates.iter().collect();
        order.sort_by(|a, b| a.cost.total_cmp(&b.cost));
        for c in order {
            let mark = if Some(c.demo) == chosen { "★" } else { "" };
            let _ = writeln!(
                md,
                "| {mark} | {} | {:.2} | {:.3} |",
                c.demo,
                c.cost * 1e3,
                c.fitness
            );
        }
        if let Some(m) = ph.message {
            let _ = writeln!(md, "\nno action: {m}");
        }
    }
    md
}

/// A scene without masks: each instance in its own colour under
/// `world/scene/instances/<id>` (the chosen two named), the plane's and the
/// gripper's removed points, and the choice in the log.
fn log_segmented(rec: &RecordingStream, file: &str, seg: Option<&Segmented>) -> Result<(), VizError> {
    let base = "world/scene/instances";
    rec.log(base, &rerun::Clear::recursive()).map_err(rerr(base))?;
    let Some(seg) = seg else {
        for path in ["world/scene/table", "world/scene/gripper_points"] {
            rec.log(path, &rerun::Clear::flat()).map_err(rerr(path))?;
        }
        return Ok(());
    };
    for (id, c) in seg.instances {
        let role = match seg.choice {
            Some((o, _, _)) if o == *id => " (object)",
            Some((_, p, _)) if p == *id => " (placement)",
            _ => "",
        };
        let path = format!("{base}/{id}");
        let colour = crate::camera::label_color(*id);
        let pts = rerun::Points3D::new(c.points.iter().copied())
            .with_radii([RADIUS])
            .with_colors([colour])
            .with_labels([format!("instance {id}{role}")]);
        rec.log(path.as_str(), &pts).map_err(rerr(&path))?;
    }
    log_cloud(rec, "world/scene/table", Some(seg.table), Some([90, 90, 90]))?;
    log_cloud(
        rec,
        "world/scene/gripper_points",
        Some(seg.gripper),
        Some([255, 0, 255]),
    )?;
    let msg = match seg.choice {
        Some((o, p, m)) => format!(
            "{file}: {} instances; object = instance {o}, placement = instance {p} (margin {m:.2})",
            seg.instances.len()
        ),
        None => format!("{file}: {} instances; no choice made", seg.instances.len()),
    };
    rec.log("log", &rerun::TextLog::new(msg).with_level("INFO"))
        .map_err(rerr("log"))
}

/// One recording's scene as `mp-ingest --inspect --rerun` shows it, at
/// tick `tick`: its cameras and, segmented without masks, the instances
/// in their own colours, the plane's band and the gripper's points, with
/// one log line per instance (`lines`). `labels` names a recording's own
/// mask ids (its `/labels`), where it has masks.
pub fn log_scene(
    rec: &RecordingStream,
    tick: i64,
    file: &str,
    cameras: &[CameraView],
    seg: Option<&Segmented>,
    labels: &BTreeMap<u32, String>,
    lines: &[String],
) -> Result<(), VizError> {
    rec.set_time_sequence("tick", tick);
    for path in ["world/cameras", "world/scene"] {
        rec.log(path, &rerun::Clear::recursive()).map_err(rerr(path))?;
    }
    // Without masks the masks' ids are the instances' (see
    // `mp_ingest::clouds::label_frames`), tinted as their points are.
    let names = match seg {
        Some(seg) => seg
            .instances
            .keys()
            .map(|&id| (id, format!("instance {id}")))
            .collect(),
        None => labels.clone(),
    };
    crate::camera::log_labels(rec, "world/cameras", &names)?;
    log_cameras(rec, "world/cameras", "world/scene/removed", cameras)?;
    log_segmented(rec, file, seg)?;
    for l in lines {
        rec.log(
            "log",
            &rerun::TextLog::new(format!("{file}: {l}")).with_level("INFO"),
        )
        .map_err(rerr("log"))?;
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
/// `gripper` is the gripper model in its TCP frame; its outline is drawn
/// at every pose.
pub fn log_episode(
    rec: &RecordingStream,
    index: usize,
    ep: &EpisodeView,
    gripper: Option<&PointCloud>,
    mut tick: i64,
) -> Result<i64, VizError> {
    let text = |level: &str, msg: String| rerun::TextLog::new(msg).with_level(level);
    // The log names the file, not the whole path: the panel is narrow.
    let file = std::path::Path::new(ep.name)
        .file_name()
        .map_or(ep.name.to_owned(), |f| f.to_string_lossy().into_owned());
    rec.set_time_sequence("tick", tick);
    rec.set_time_sequence("episode", index as i64);
    // Nothing of the previous episode stays on screen.
    for path in [
        "world/cameras",
        "world/scene",
        "world/predicted",
        "world/expert",
        "world/match",
    ] {
        rec.log(path, &rerun::Clear::recursive()).map_err(rerr(path))?;
    }
    if let Some(e) = ep.error {
        rec.log("log", &text("ERROR", format!("{}: {e}", ep.name)))
            .map_err(rerr("log"))?;
        return Ok(tick + 1);
    }
    if let Some(labels) = ep.labels {
        log_labels(rec, "world", labels)?;
    }
    for w in ep.warnings {
        rec.log("log", &text("WARN", format!("{file}: {w}")))
            .map_err(rerr("log"))?;
    }
    let outline = crate::gripper::outline(gripper);
    for s in &ep.steps {
        for (k, ph) in s.phases.iter().enumerate() {
            rec.set_time_sequence("tick", tick);
            rec.set_time_sequence("episode", index as i64);
            rec.set_time_sequence("step", s.step as i64);
            tick += 1;
            if k == 0 {
                log_cloud(rec, "world/scene/object", s.object.map(|o| o.1), None)?;
                log_cloud(rec, "world/scene/placement", s.placement.map(|o| o.1), None)?;
                log_cameras(rec, "world/cameras", "world/scene/removed", &s.cameras)?;
                log_segmented(rec, &file, s.segmented.as_ref())?;
                rec.log(
                    "candidates",
                    &rerun::TextDocument::from_markdown(candidates_table(&file, s)),
                )
                .map_err(rerr("candidates"))?;
            }
            let phase = ph.phase;
            let err = match (ph.expert, ph.tcp) {
                (Some(e), Some(t)) => Some(mp_library::pose::pose_error(&e, &t)),
                _ => None,
            };
            let label = match err {
                Some((te, re)) => format!("predicted {phase}: {:.1} mm, {re:.1}°", te * 1e3),
                None => format!("predicted {phase}"),
            };
            log_tcp(
                rec,
                &format!("world/predicted/{phase}"),
                ph.tcp.as_ref(),
                &outline,
                PREDICTED,
                &label,
            )?;
            log_tcp(
                rec,
                &format!("world/expert/{phase}"),
                ph.expert.as_ref(),
                &outline,
                EXPERT,
                &format!("expert {phase}"),
            )?;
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
            let head = format!("{file} step {} {phase}", s.step);
            let line = match (ph.tcp, ph.message) {
                (Some(t), _) => {
                    let v = t.translation.vector;
                    let demo = ph.demo.map_or("?", |d| d.episode.as_str());
                    let cost = ph
                        .candidates
                        .iter()
                        .find(|c| Some(c.demo) == ph.demo.map(|d| d.episode.as_str()))
                        .map_or(String::new(), |c| format!(" (cost {:.2} mm)", c.cost * 1e3));
                    text(
                        if err.is_some_and(|(te, re)| te > 0.01 || re > 10.0) {
                            "WARN"
                        } else {
                            "INFO"
                        },
                        format!(
                            "{head}: demo {demo}{cost} of {}, TCP ({:+.3}, {:+.3}, {:+.3}){}",
                            ph.candidates.len(),
                            v.x,
                            v.y,
                            v.z,
                            err.map_or(String::new(), |(te, re)| format!(
                                ", {:.1} mm {re:.1}° from the expert",
                                te * 1e3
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
