//! One recording through the policy: the session read (ingest), the
//! scene observed at each step's start, and the policy's predictions for
//! every step. This is the glue between the reader and the engine; it
//! lives here so that neither library crate depends on the other.

use std::collections::BTreeMap;
use std::path::Path;

use mp_infer::policy::{DemoBank, Episode, PolicyConfig, Prediction, StepScene, predict_step, refusal};
use mp_ingest::clouds::{CameraFrame, observe_frames, observe_split};
use mp_ingest::demos::observation_times;
use mp_ingest::{Profile, Session, keyframes};
use mp_library::{Phase, PointCloud};

/// Runs the policy on one log.
///
/// Errors that concern the whole log (unreadable, no task, a task the
/// library lacks) are returned; a step that cannot be predicted (a part
/// out of view, no demo for a key) becomes a refusal in the output and
/// the other steps go on.
pub fn infer_log(
    path: &Path,
    profile: &Profile,
    bank: &DemoBank,
    cfg: &PolicyConfig,
    task_override: Option<&str>,
) -> Result<Episode, String> {
    let session = Session::open(path, profile).map_err(|e| e.to_string())?;
    let task = task_override
        .map(str::to_owned)
        .or_else(|| session.task.clone())
        .ok_or("no task in the log (pass --task)")?;
    let steps = bank.steps_of(&task);
    if steps.is_empty() {
        return Err(format!(
            "task '{task}' is not in the library (it holds: {})",
            bank.tasks().join(", ")
        ));
    }
    if let Some(why) = session.no_camera() {
        return Err(why);
    }
    let expert = keyframes(&session, profile).ok().map(|k| k.0);
    let times = match &expert {
        Some(e) => observation_times(&session, e),
        None => observation_times(&session, &[]),
    };
    let voxel = cfg.registration.voxel;
    // The session's own warnings first (a cut-off file read up to the
    // cut, damaged chunks): they say why a prediction may be missing.
    let mut warnings = session.warnings.clone();
    let geometric = profile.geometric(&session.cameras).map_err(|e| e.to_string())?;
    let (views, splits) = observe_split(&session, profile, &times, voxel, &mut warnings);
    let mut out = Vec::new();
    let mut scenes = Vec::new();
    let mut moved = moved_labels(&session.labels, &steps);
    // Without names, the instance each step chose as its object, by step.
    let mut chosen = vec![u32::MAX; moved.len()];
    for (step, object, placement) in &steps {
        let phases = Phase::ALL;
        let keys = phases.map(|ph| mp_library::key_for(ph, object, placement));
        let refuse_all = |out: &mut Vec<Prediction>, why: &str| {
            for (phase, key) in phases.iter().zip(&keys) {
                out.push(refusal(*step, *phase, key, why.to_owned()));
            }
        };
        // The observations are the steps' own, by step number (1-based):
        // a step the library lacks must not shift the later ones.
        let Some(_) = (*step as usize).checked_sub(1).and_then(|i| views.get(i)) else {
            refuse_all(
                &mut out,
                "needs the scene after the previous step, which this log does not show",
            );
            continue;
        };
        let seen;
        // Without labels, or where the library's parts have no label
        // names (demos recorded without masks), the instances that look
        // like the demos' parts. A labelled scene without the named part
        // says it is not in view.
        let roles = mp_ingest::demos::role_names(&task, *step as usize);
        let unnamed = (object, placement) == (&roles.0, &roles.1);
        let choice;
        let (ob, pl) = if geometric || unnamed {
            if let Some(Some(Err(e))) = splits.get(*step as usize - 1) {
                refuse_all(&mut out, &e.to_string());
                continue;
            }
            // An instance the hand hides here is taken from where it was
            // seen, where no step since moved it; not after a step that
            // chose nothing, whose moved part's old place would look
            // hidden.
            let k = *step as usize - 1;
            let since = &chosen[..k.min(chosen.len())];
            seen = if since.contains(&u32::MAX) {
                views[k].clone()
            } else if geometric {
                mp_ingest::demos::with_hidden_scene(&views, k, since, voxel)
            } else {
                mp_ingest::demos::with_hidden(&views, k, since)
            };
            let parts: BTreeMap<u32, mp_library::PointCloud> = seen
                .iter()
                .filter(|(id, _)| {
                    geometric
                        || !session
                            .labels
                            .get(id)
                            .is_some_and(|l| mp_ingest::demos::is_gripper(l))
                })
                .map(|(id, c)| (*id, c.clone()))
                .collect();
            match mp_infer::identity::choose(bank, &task, *step, object, placement, &parts) {
                Ok(c) => {
                    let got = (seen.get(&c.object), seen.get(&c.placement));
                    if let Some(m) = chosen.get_mut(k) {
                        *m = c.object;
                    }
                    choice = Some(c);
                    got
                }
                Err(why) => {
                    refuse_all(&mut out, &why.to_string());
                    continue;
                }
            }
        } else {
            // A labelled part the hand hides here is taken from the last
            // observation that saw it, where no step since moved it.
            let k = *step as usize - 1;
            seen = mp_ingest::demos::with_hidden(&views, k, &moved[..k.min(moved.len())]);
            // A label shared by several instances (a class, not an
            // instance: two mugs) is resolved by the demos' looks.
            match mp_infer::identity::by_label(bank, &task, *step, object, placement, &session.labels, &seen)
            {
                Ok(named) => {
                    if let Some(m) = moved.get_mut(k) {
                        *m = named.object;
                    }
                    choice = named.choice;
                    (seen.get(&named.object), seen.get(&named.placement))
                }
                Err(why) => {
                    refuse_all(&mut out, &why.to_string());
                    continue;
                }
            }
        };
        if let (Some(o), Some(p)) = (ob, pl) {
            scenes.push(StepScene {
                step: *step,
                object: (object.clone(), o.clone()),
                placement: (placement.clone(), p.clone()),
            });
        }
        let (Some(ob), Some(pl)) = (ob, pl) else {
            let missing = if ob.is_none() { object } else { placement };
            refuse_all(&mut out, &format!("the {missing} is not in view"));
            continue;
        };
        let mut preds = predict_step(bank, cfg, *step, object, placement, ob, pl);
        for (i, p) in preds.iter_mut().enumerate() {
            p.choice = choice.clone();
            p.expert = expert
                .as_ref()
                .and_then(|e| e.get((*step as usize).checked_sub(1)?))
                .map(|s| [&s.pick, &s.preplace, &s.place][i].tcp);
        }
        out.extend(preds);
    }
    let segmented = steps
        .iter()
        .filter_map(|(step, _, _)| {
            let k = (*step as usize).checked_sub(1)?;
            let split = splits.get(k)?.as_ref()?.as_ref().ok()?;
            Some(mp_infer::policy::SegmentedStep {
                step: *step,
                instances: views.get(k)?.clone(),
                table: split.table.clone(),
                gripper: split.gripper.clone(),
            })
        })
        .collect();
    Ok(Episode {
        task,
        predictions: out,
        scenes,
        warnings,
        segmented,
    })
}

/// The label each step moves, by step number (index `step - 1`; a step
/// without a labelled object moves nothing): what `with_hidden` needs to
/// know which earlier sightings still hold.
pub fn moved_labels(labels: &BTreeMap<u32, String>, steps: &[(u32, String, String)]) -> Vec<u32> {
    let mut moved = vec![u32::MAX; steps.iter().map(|s| s.0 as usize).max().unwrap_or(0)];
    for (step, object, _) in steps {
        let id = labels.iter().find(|(_, n)| *n == object).map(|(id, _)| *id);
        if let (Some(m), Some(id)) = ((*step as usize).checked_sub(1).and_then(|i| moved.get_mut(i)), id) {
            *m = id;
        }
    }
    moved
}

/// The cloud of the part labelled `name` in one observation, if it is in
/// view (three points at least): how a masked recording's step finds its
/// object and placement.
pub fn labelled<'a>(
    session: &Session,
    view: &'a BTreeMap<u32, PointCloud>,
    name: &str,
) -> Option<&'a PointCloud> {
    session
        .labels
        .iter()
        .find(|(_, n)| *n == name)
        .and_then(|(id, _)| view.get(id))
        .filter(|c| c.len() >= 3)
}

/// Per step, every camera's frame; and the recording's instance labels.
pub type ObservedFrames = (Vec<Vec<CameraFrame>>, BTreeMap<u32, String>);

/// The cameras' frames at each step's observation (the frame sets and
/// front end that [`infer_log`] and ingest observe), and the recording's
/// instance labels: what a viewer shows beside a prediction or a demo.
pub fn observation_frames(path: &Path, profile: &Profile, voxel: f64) -> Result<ObservedFrames, String> {
    let session = Session::open(path, profile).map_err(|e| e.to_string())?;
    let expert = keyframes(&session, profile).ok().map(|k| k.0);
    let times = observation_times(&session, expert.as_deref().unwrap_or(&[]));
    let mut warnings = Vec::new();
    let (_, frames) = observe_frames(&session, profile, &times, voxel, &mut warnings);
    Ok((frames, session.labels.clone()))
}
