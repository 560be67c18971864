//! The Match Policy: register a new scene's parts onto stored demos and read
//! the action off the registrations.
//!
//! For a key, each demo sample holds its two parts in their goal
//! configuration (`T_a P_a`, `T_b P_b`). Registering the observed parts onto
//! them gives `T̂_a`, `T̂_b`; then `a_pick = T̂_b⁻¹ T̂_a` and
//! `a_place = T̂_a⁻¹ T̂_b` (gripper place pose `a_place · a_pick`). This is
//! the part-aware variant: each observed part is registered to its own part
//! of `P_ab`, and for pick the gripper's `T̂_a` is the demo's pick pose,
//! known exactly. The best (demo, seed) by mean fitness wins.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use mp_ingest::clouds::observe;
use mp_ingest::demos::observation_times;
use mp_ingest::{Profile, Session, keyframes};
use mp_library::{DemoSample, PointCloud, Pose};
use rayon::prelude::*;

use crate::registration::{PreparedCloud, RegistrationConfig, register_prepared};

#[derive(Clone, Debug)]
pub struct PolicyConfig {
    /// RANSAC seeds per demo. Default 5.
    pub seeds: u64,
    /// Use only the first N demos per key.
    pub demos: Option<usize>,
    /// Below this mean fitness a step has no confident action. Default 0.3.
    pub min_fitness: f64,
    pub registration: RegistrationConfig,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            seeds: 5,
            demos: None,
            min_fitness: 0.3,
            registration: RegistrationConfig::default(),
        }
    }
}

/// A demo sample with its parts prepared for registration, once per run.
pub struct Demo {
    pub sample: DemoSample,
    a: PreparedCloud,
    b: PreparedCloud,
}

fn bare(c: &PointCloud) -> PointCloud {
    PointCloud {
        normals: None,
        ..c.clone()
    }
}

/// The library's samples, grouped by key, prepared.
pub struct DemoBank {
    pub by_key: BTreeMap<String, Vec<Demo>>,
}

impl DemoBank {
    pub fn new(samples: Vec<DemoSample>, cfg: &PolicyConfig) -> Self {
        let r = &cfg.registration;
        let mut by_key: BTreeMap<String, Vec<Demo>> = BTreeMap::new();
        for s in samples {
            let a = bare(&s.part_a.transformed(&s.t_a));
            let b = bare(&s.part_b.transformed(&s.t_b));
            let (Ok(a), Ok(b)) = (
                PreparedCloud::new(&a, r.voxel, &r.normals, None, "demo part a"),
                PreparedCloud::new(&b, r.voxel, &r.normals, None, "demo part b"),
            ) else {
                continue;
            };
            let list = by_key.entry(s.key.clone()).or_default();
            if cfg.demos.is_none_or(|n| list.len() < n) {
                list.push(Demo { sample: s, a, b });
            }
        }
        Self { by_key }
    }

    /// (step, object, placement) of a task, from its pick samples.
    pub fn steps_of(&self, task: &str) -> Vec<(u32, String, String)> {
        let mut out: BTreeMap<u32, (String, String)> = BTreeMap::new();
        for demos in self.by_key.values() {
            for d in demos
                .iter()
                .filter(|d| d.sample.task == task && d.sample.phase == "pick")
            {
                out.entry(d.sample.step)
                    .or_insert((d.sample.object.clone(), d.sample.placement.clone()));
            }
        }
        out.into_iter().map(|(k, (o, p))| (k, o, p)).collect()
    }
}

/// One predicted (or refused) action.
#[derive(Clone, Debug)]
pub struct Prediction {
    pub step: u32,
    pub phase: String,
    pub key: String,
    /// Predicted TCP pose in the world frame; `None` when no confident action.
    pub tcp: Option<Pose>,
    pub fitness: f64,
    pub demo: String,
    /// The expert's own keyframe pose, when the log holds one.
    pub expert: Option<Pose>,
    pub error: Option<String>,
    pub ms: f64,
}

fn refusal(step: u32, phase: &str, key: &str, why: String) -> Prediction {
    Prediction {
        step,
        phase: phase.into(),
        key: key.into(),
        tcp: None,
        fitness: 0.0,
        demo: String::new(),
        expert: None,
        error: Some(why),
        ms: 0.0,
    }
}

/// Best (T̂_a, T̂_b, mean fitness, demo) for a key over demos and seeds.
fn best_match(
    bank: &DemoBank,
    key: &str,
    obs_a: Option<&PreparedCloud>,
    obs_b: &PreparedCloud,
    cfg: &PolicyConfig,
) -> Option<(Pose, Pose, f64, String)> {
    let demos = bank.by_key.get(key)?;
    let jobs: Vec<(usize, u64)> = (0..demos.len())
        .flat_map(|d| (0..cfg.seeds).map(move |s| (d, s)))
        .collect();
    let results: Vec<(usize, Pose, Pose, f64)> = jobs
        .par_iter()
        .map(|&(d, seed)| {
            let demo = &demos[d];
            let rb = register_prepared(obs_b, &demo.b, &cfg.registration, seed);
            let (ta, fa) = match obs_a {
                Some(a) => {
                    let ra = register_prepared(a, &demo.a, &cfg.registration, seed);
                    (ra.transform, ra.fitness)
                }
                // Pick: the gripper's pose is the demo's, exactly.
                None => (demo.sample.t_a, rb.fitness),
            };
            (d, ta, rb.transform, 0.5 * (fa + rb.fitness))
        })
        .collect();
    let best = results.into_iter().reduce(|a, b| {
        if b.3 > a.3 || (b.3 == a.3 && (b.0, 0) < (a.0, 0)) {
            b
        } else {
            a
        }
    })?;
    Some((best.1, best.2, best.3, demos[best.0].sample.episode.clone()))
}

/// Runs the policy on one log; returns the task it ran and the predictions.
pub fn infer_log(
    path: &Path,
    profile: &Profile,
    bank: &DemoBank,
    cfg: &PolicyConfig,
    task_override: Option<&str>,
) -> Result<(String, Vec<Prediction>), String> {
    let session = Session::open(path, profile).map_err(|e| e.to_string())?;
    let task = task_override
        .map(str::to_owned)
        .or_else(|| session.task.clone())
        .ok_or("no task in the log (pass --task)")?;
    let steps = bank.steps_of(&task);
    if steps.is_empty() {
        return Err(format!("task '{task}' is not in the library"));
    }
    let expert = keyframes(&session, profile).ok().map(|k| k.0);
    let times = match &expert {
        Some(e) => observation_times(&session, e),
        None => observation_times(&session, &[]),
    };
    let voxel = cfg.registration.voxel;
    let mut warnings = Vec::new();
    let views = observe(&session, profile, &times, voxel, &mut warnings);
    let mut out = Vec::new();
    for (k, (step, object, placement)) in steps.iter().enumerate() {
        let keys = [
            ("pick", mp_library::key_for("pick", object, placement)),
            ("preplace", mp_library::key_for("preplace", object, placement)),
            ("place", mp_library::key_for("place", object, placement)),
        ];
        let Some(view) = views.get(k) else {
            for (phase, key) in &keys {
                out.push(refusal(
                    *step,
                    phase,
                    key,
                    "needs the scene after the previous step, which this log does not show".into(),
                ));
            }
            continue;
        };
        let find = |name: &str| {
            session
                .labels
                .iter()
                .find(|(_, n)| *n == name)
                .and_then(|(id, _)| view.get(id))
                .filter(|c| c.len() >= 3)
                .map(bare)
        };
        let (Some(ob), Some(pl)) = (find(object), find(placement)) else {
            for (phase, key) in &keys {
                out.push(refusal(
                    *step,
                    phase,
                    key,
                    format!("the {object} or the {placement} is not in view"),
                ));
            }
            continue;
        };
        let r = &cfg.registration;
        let prep = |c: &PointCloud, w| {
            PreparedCloud::new(c, r.voxel, &r.normals, None, w).map_err(|e| e.to_string())
        };
        let (obs_b, obs_a) = (prep(&ob, "observed object")?, prep(&pl, "observed placement")?);
        let started = Instant::now();
        let pick = best_match(bank, &keys[0].1, None, &obs_b, cfg);
        let expert_of = |phase: usize| {
            expert
                .as_ref()
                .and_then(|e| e.get(k))
                .map(|s| [&s.pick, &s.preplace, &s.place][phase].tcp)
        };
        let Some((ta, tb, fit, demo)) = pick else {
            for (phase, key) in &keys {
                out.push(refusal(*step, phase, key, format!("no demo for '{key}'")));
            }
            continue;
        };
        let a_pick = tb.inverse() * ta;
        out.push(Prediction {
            step: *step,
            phase: "pick".into(),
            key: keys[0].1.clone(),
            tcp: (fit >= cfg.min_fitness).then_some(a_pick),
            fitness: fit,
            demo,
            expert: expert_of(0),
            error: (fit < cfg.min_fitness).then(|| format!("no confident action (fitness {fit:.2})")),
            ms: started.elapsed().as_secs_f64() * 1e3,
        });
        for (i, (phase, key)) in keys.iter().enumerate().skip(1) {
            let t0 = Instant::now();
            match best_match(bank, key, Some(&obs_a), &obs_b, cfg) {
                Some((ta, tb, fit, demo)) => {
                    let a = ta.inverse() * tb;
                    out.push(Prediction {
                        step: *step,
                        phase: (*phase).into(),
                        key: key.clone(),
                        tcp: (fit >= cfg.min_fitness).then_some(a * a_pick),
                        fitness: fit,
                        demo,
                        expert: expert_of(i),
                        error: (fit < cfg.min_fitness)
                            .then(|| format!("no confident action (fitness {fit:.2})")),
                        ms: t0.elapsed().as_secs_f64() * 1e3,
                    });
                }
                None => out.push(refusal(*step, phase, key, format!("no demo for '{key}'"))),
            }
        }
    }
    Ok((task, out))
}
