//! A recorded session streamed to a server as a robot would: at each
//! step's observation, the step's object and placement clouds (the same
//! front end as `mp-infer`), one request per step, and the replies as
//! prediction rows.

use mp_ingest::clouds::observe_split;
use mp_ingest::demos::observation_times;
use mp_ingest::{Profile, Session, keyframes};
use mp_library::predictions::PredictionRecord;
use mp_library::{Phase, key_for};

use super::msgpack::Value;
use super::{Client, reply_pose, request};

/// The steps the server's metadata lists for `task`.
fn steps(metadata: &Value, task: &str) -> Vec<(u32, String, String)> {
    let Some(Value::Array(steps)) = metadata.get("tasks").and_then(|t| t.get(task)) else {
        return Vec::new();
    };
    steps
        .iter()
        .filter_map(|s| {
            Some((
                u32::try_from(s.get("step")?.as_u64()?).ok()?,
                s.get("object")?.as_str()?.to_owned(),
                s.get("placement")?.as_str()?.to_owned(),
            ))
        })
        .collect()
}

/// A session's requests, one per step the server serves for its task
/// (at the step's observation, through `mp-infer`'s front end), with the
/// reason where a step cannot be asked (a part out of view).
pub struct StepRequests {
    pub task: String,
    pub expert: Option<Vec<mp_ingest::Step>>,
    pub steps: Vec<(u32, String, String, Result<Value, String>)>,
}

/// With `cameras`, each request carries the step's camera images (the
/// camera form) instead of its segmented clouds.
pub fn step_requests(
    path: &std::path::Path,
    profile: &Profile,
    metadata: &Value,
    voxel: f64,
    cameras: bool,
) -> Result<StepRequests, String> {
    let session = Session::open(path, profile).map_err(|e| e.to_string())?;
    let task = session.task.clone().ok_or("no task in the log")?;
    let geometric = profile.geometric(&session.cameras).map_err(|e| e.to_string())?;
    if geometric && !cameras {
        return Err(
            "a recording without masks is replayed in the camera form only (--cameras): its instances are found \
             by the server"
                .into(),
        );
    }
    let served = steps(metadata, &task);
    if served.is_empty() {
        return Err(format!("task '{task}' is not served"));
    }
    let expert = keyframes(&session, profile).ok().map(|k| k.0);
    let times = observation_times(&session, expert.as_deref().unwrap_or(&[]));
    let mut warnings = Vec::new();
    let (views, _) = if cameras {
        (Vec::new(), Vec::new())
    } else {
        observe_split(&session, profile, &times, voxel, &mut warnings)
    };
    let openings = if geometric {
        mp_ingest::keyframes::opening(&session, profile).unwrap_or_default()
    } else {
        Vec::new()
    };
    let images = if cameras {
        mp_ingest::clouds::views(&session, profile, &times, &mut warnings)
    } else {
        Vec::new()
    };
    let labels = Value::Map(
        session
            .labels
            .iter()
            .map(|(id, n)| (Value::UInt(*id as u64), Value::str(n.clone())))
            .collect(),
    );
    // A labelled part the hand hides is taken from where it was seen, as
    // `mp-infer` takes it.
    let moved = crate::episode::moved_labels(&session.labels, &served);
    let steps = served
        .into_iter()
        .map(|(step, object, placement)| {
            let seen = (step as usize)
                .checked_sub(1)
                .filter(|&k| k < views.len())
                .map(|k| mp_ingest::demos::with_hidden(&views, k, &moved[..k.min(moved.len())]));
            let find = |name: &str| crate::episode::labelled(&session, seen.as_ref()?, name);
            if cameras {
                let k = (step as usize).checked_sub(1);
                let req = k
                    .and_then(|i| images.get(i).zip(times.get(i)))
                    .map(|(v, &t)| {
                        let mut m = vec![
                            (Value::str("task"), Value::str(task.clone())),
                            (Value::str("step"), Value::UInt(step as u64)),
                            (
                                Value::str("cameras"),
                                Value::Array(
                                    v.iter()
                                        .map(|v| super::camera::view_value(v, !geometric))
                                        .collect(),
                                ),
                            ),
                        ];
                        if geometric {
                            // The gripper as the front end takes it from the
                            // recording: its TF pose, and the opening
                            // nearest the observation.
                            if let Ok(tcp) = session.tf.lookup(profile.world(), profile.gripper(), t) {
                                m.extend(super::camera::pose_values("tcp", &tcp));
                            }
                            let opening = openings
                                .iter()
                                .filter(|o| o.1.is_finite())
                                .min_by_key(|(s, _)| s.abs_diff(t))
                                .map_or(0.08, |o| o.1.clamp(0.0, 0.12));
                            m.push((Value::str("opening"), Value::F64(opening)));
                        } else {
                            m.push((Value::str("labels"), labels.clone()));
                        }
                        Value::Map(m)
                    })
                    .ok_or_else(|| "the log does not show this step's scene".to_owned());
                return (step, object, placement, req);
            }
            let req = match (find(&object), find(&placement)) {
                (Some(o), Some(p)) => Ok(request(&task, step, o, p)),
                (None, _) => Err(format!("the {object} is not in view")),
                (_, None) => Err(format!("the {placement} is not in view")),
            };
            (step, object, placement, req)
        })
        .collect();
    Ok(StepRequests { task, expert, steps })
}

/// Replays one session; a step the server refuses becomes a row without
/// a pose (its reason in `message`), as in `mp-infer`'s output.
pub fn replay(
    path: &std::path::Path,
    profile: &Profile,
    client: &mut Client,
    voxel: f64,
    cameras: bool,
) -> Result<Vec<PredictionRecord>, String> {
    let StepRequests { task, expert, steps } =
        step_requests(path, profile, &client.metadata, voxel, cameras)?;
    let episode = path.display().to_string();
    let mut rows = Vec::new();
    for (step, object, placement, req) in &steps {
        let reply = match req {
            Ok(r) => client.infer(r),
            Err(e) => Err(e.clone()),
        };
        // A mask-free camera request's chosen instances, as `mp-infer`
        // writes them beside its predictions.
        let chosen = reply.as_ref().map_or((None, None, None), |r| {
            let id = |k: &str| {
                r.get(k)
                    .and_then(Value::as_u64)
                    .and_then(|v| u32::try_from(v).ok())
            };
            (
                id("object_instance"),
                id("placement_instance"),
                r.get("choice_margin").and_then(Value::as_f64),
            )
        });
        let row = |phase: Phase, tcp, demo: String, fitness: f64, message: Option<String>| PredictionRecord {
            episode: episode.clone(),
            task: task.clone(),
            step: *step,
            phase,
            key: key_for(phase, object, placement),
            tcp,
            fitness,
            demo,
            expert: expert
                .as_ref()
                .and_then(|e| e.get((*step as usize).checked_sub(1)?))
                .map(|s| [&s.pick, &s.preplace, &s.place][phase as usize].tcp),
            message,
            object_instance: chosen.0,
            placement_instance: chosen.1,
            choice_margin: chosen.2,
            candidates: Vec::new(),
        };
        for phase in Phase::ALL {
            rows.push(match &reply {
                Ok(r) => {
                    let name = phase.to_string();
                    let demo = r
                        .get(&format!("{name}_demo"))
                        .and_then(Value::as_str)
                        .unwrap_or("")
                        .to_owned();
                    let fitness = r
                        .get(&format!("{name}_fitness"))
                        .and_then(Value::as_f64)
                        .unwrap_or(0.0);
                    let tcp = reply_pose(r, phase);
                    let why = tcp.is_none().then(|| {
                        r.get("refusal")
                            .and_then(Value::as_str)
                            .unwrap_or("no confident action")
                            .to_owned()
                    });
                    row(phase, tcp, demo, fitness, why)
                }
                Err(e) => row(phase, None, String::new(), 0.0, Some(e.clone())),
            });
        }
    }
    Ok(rows)
}
