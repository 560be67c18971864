//! The Match Policy: register a new scene's parts onto stored demos and read
//! the action off the registrations.
//!
//! For a key, each demo sample holds its two parts in their goal
//! configuration (`T_a P_a`, `T_b P_b`). Registering the observed parts onto
//! them gives `T̂_a`, `T̂_b`; then `a_pick = T̂_b⁻¹ T̂_a` and
//! `a_place = T̂_a⁻¹ T̂_b` (gripper place pose `a_place · a_pick`). This is
//! the part-aware variant: each observed part is registered to its own part
//! of `P_ab`, and for pick the gripper's `T̂_a` is the demo's pick pose,
//! known exactly. The best (demo, seed) by mean registration score (the
//! two-way truncated Chamfer distance, see `registration`) wins.
//!
//! Demos are registered a round at a time (one per key by default), and
//! once every key's best match so far is sure (it fits to 0.98, or a
//! second demo gives the same action; a small part's fit waits for a
//! second demo) the rest are skipped: most of a
//! 10-demo run's time went to demos that could not beat a first one
//! (`PolicyConfig::demos_per_round`, `sure_fitness`).

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use mp_library::{DemoSample, Phase, PointCloud, Pose};
use rayon::prelude::*;

use crate::registration::evaluate::evaluate;
use crate::registration::{
    PreparedCloud, Registration, RegistrationConfig, TurnTest, Unseen, register_seeds, shape_score,
};

/// Which cloud each observed part is registered onto.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Variant {
    /// Each observed part onto its own part of `P_ab`; for pick the
    /// gripper's `T̂_a` is the demo's pick pose, known exactly.
    #[default]
    PartAware,
    /// The paper's: each observed part (and for pick the gripper model)
    /// onto the whole combined cloud `P_ab`.
    Whole,
}

#[derive(Clone, Debug)]
pub struct PolicyConfig {
    /// RANSAC seeds per demo. Default 5.
    pub seeds: u64,
    /// Use only the first N demos per key.
    pub demos: Option<usize>,
    /// Below this mean fitness a step has no confident action. Default 0.3.
    pub min_fitness: f64,
    pub variant: Variant,
    /// Leave out demos recorded from this source (content hash): how
    /// `--holdout` runs a library's own sessions against the rest.
    pub exclude_source: Option<String>,
    /// Demos are registered this many at a time (per key, in the bank's
    /// order), and the rest are skipped once every key has a sure match
    /// (see `sure_fitness`). `None` registers them all at once. Default
    /// `Some(1)`: a key's parts are registered side by side, which fills
    /// two cores, and a large part (a door, a plate) that is sure after one
    /// demo then costs one demo (against rounds of two, open-door 0.58 → 0.45 s
    /// per episode). The rounds do not depend on the thread count, so
    /// neither does the result.
    pub demos_per_round: Option<usize>,
    /// A key's best match so far is sure when, where both clouds carry a
    /// print, it agrees on it (albedo disagreement at most the multi-start's
    /// `above_color_disagreement`), and either every part it registers
    /// fits at least this well (fitness, see `Registration::fitness`; a
    /// large part whose seeds agreed, `sure_fitness_large`) or another
    /// demo whose print agrees gives the same action (the same grasp, or a
    /// motion that puts the observed object in the same place up to its
    /// symmetry). A fit alone is sure after one demo only where every
    /// registered part is large (its source has at least
    /// `MultistartConfig::trust_agreeing_seeds_above` points at the base
    /// voxel); a small part waits for a second demo where the key has
    /// one. Default 0.98: right
    /// registrations of whole parts score 0.98-1.0; with one demo the
    /// benchmark tasks already succeed on 107 of 108 keyframes, so a
    /// demo that fits this well leaves the others little to add.
    pub sure_fitness: f64,
    /// The fitness that is sure for a large part whose RANSAC seeds
    /// agreed (`Registration::seeds_agree_on_large`). Default 0.95: a
    /// one-sided view of a rack overlaps a demo's by 0.79-0.97 at its
    /// right pose, so 0.98 would never stop there; with no bar at all, a
    /// door whose seeds agreed on its flipped turn ended the rounds on a
    /// miscalibrated rig (open-door lost 1 of 12 keyframes).
    pub sure_fitness_large: f64,
    /// The object's registrations (at pick and place) are levelled where
    /// they tip the vertical by at most this many degrees (see
    /// `RegistrationConfig::level_below`); the placement's keep every
    /// rotation. Default 20°. A part small enough to grasp is a few
    /// hundred points, and on a stereo rig its fattened edges tip it by
    /// 2-13° (a duck 10.8° and 12.9°, a block without masks 10.0°, all
    /// resting upright); the other rests of these benchmarks' parts are a
    /// quarter turn or more away (a part leaning in a rack would not be). A placement's broad top pins its tilt, which then carries the
    /// rig's own (policy-dev-stereo from 1 / 3 demos: 70 / 80 % -> 75 /
    /// 85 % levelling objects, 70 / 80 % levelling both, 65 / 75 %
    /// levelling placements only, where the peg's fixture lost its yaw).
    /// At 10° the block was picked tipped 7° and missed.
    pub level_object_below: f64,
    /// The object's registrations look again at rivals a large turn away
    /// (see `TurnTest`): an object's yaw decides the grasp, and a mug's is
    /// its handle's, a tenth of its points. Default on. The placement's
    /// keep the engine's choice: seen from one side, a plate's turns move
    /// the unseen side onto the seen one, and without masks those points
    /// of disagreement differed by 4-6 mm either way
    /// (policy-dev-stereo without masks, from three demos: a mug put
    /// 65 mm off its plate's centre).
    pub object_turns: Option<TurnTest>,
    pub registration: RegistrationConfig,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            seeds: 5,
            demos: None,
            min_fitness: 0.3,
            variant: Variant::default(),
            exclude_source: None,
            demos_per_round: Some(1),
            sure_fitness: 0.98,
            sure_fitness_large: 0.95,
            level_object_below: 20.0,
            object_turns: Some(TurnTest::default()),
            // Recordings follow REP 103: the world frame is z-up, and a
            // step's parts rest on the table when it is observed. The
            // score's backward cap is as wide as its forward one: what
            // tells a mug's yaw from one demo is the demo's handle, which
            // a wrong yaw leaves 2-3 cm from any observed point, and at
            // the engine's 1 cm cap it cost a third of that (policy-dev's
            // mug from one demo: 3 of 8 at 2.5 voxels, 6 of 8 at 10).
            registration: {
                let r = RegistrationConfig::default();
                RegistrationConfig {
                    up: Some([0.0, 0.0, 1.0]),
                    score_cap_target: r.score_cap,
                    score_unseen: Some(Unseen {
                        cap: r.voxel,
                        margin: 0.5 * r.voxel,
                    }),
                    ..r
                }
            },
        }
    }
}

/// Where one part's estimated pose `T̂` comes from.
#[derive(Clone, Copy, Debug)]
enum Side {
    /// Known without registration (the gripper at pick, part-aware).
    Known(Pose),
    /// Register `source` onto bank cloud `target`; `T̂ = then · transform`.
    Register {
        source: Source,
        target: usize,
        then: Pose,
    },
}

impl Side {
    /// The part's estimated pose `T̂` and the registration it comes from
    /// (none for a known pose); `None` before it is registered.
    fn estimate(self, cache: &Cache) -> Option<(Pose, Option<&Registration>)> {
        match self {
            Side::Known(p) => Some((p, None)),
            Side::Register { source, target, then } => {
                let r = cache.get(&(source, target))?;
                Some((then * r.transform, Some(r)))
            }
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Source {
    /// The observed placement (part a of a (pre)place).
    ObservedA,
    /// The observed object (part b).
    ObservedB,
    /// A bank cloud: the gripper model, for pick in the whole variant.
    Bank(usize),
}

/// A demo sample and how each of its parts is matched.
pub struct Demo {
    pub sample: DemoSample,
    a: Side,
    b: Side,
}

/// The library's samples, grouped by key, with their clouds prepared once
/// per run. Clouds shared between samples (a demo's object is the same
/// cloud in its pick, preplace and place samples, only moved) are stored
/// once, in the demo's recorded frame, so that one registration serves
/// every sample: registering onto `T P` is registering onto `P`, then `T`.
pub struct DemoBank {
    pub by_key: BTreeMap<String, Vec<Demo>>,
    clouds: Vec<PreparedCloud>,
}

fn cloud_hash(c: &PointCloud) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: u32| {
        h ^= v as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    };
    for p in &c.points {
        p.iter().for_each(|x| eat(x.to_bits()));
    }
    for col in c.colors.iter().flatten() {
        eat(u32::from_le_bytes([col[0], col[1], col[2], 0]));
    }
    h
}

impl DemoBank {
    pub fn new(samples: Vec<DemoSample>, cfg: &PolicyConfig) -> Self {
        let r = &cfg.registration;
        let mut clouds = Vec::new();
        let mut seen: HashMap<(u64, usize), usize> = HashMap::new();
        let mut intern = |c: &PointCloud, clouds: &mut Vec<PreparedCloud>| -> Option<usize> {
            let key = (cloud_hash(c), c.len());
            if let Some(&i) = seen.get(&key) {
                return Some(i);
            }
            // A library stores no view hints: its outward normals turn into
            // the material inside a hole, so a demo's cloud hides nothing
            // (see `evaluate::Unseen`).
            let bare = PointCloud {
                normals: None,
                ..c.clone()
            };
            let p = PreparedCloud::canonical(&bare, r.voxel, &r.normals, "demo part").ok()?;
            clouds.push(p);
            seen.insert(key, clouds.len() - 1);
            Some(clouds.len() - 1)
        };
        let mut by_key: BTreeMap<String, Vec<Demo>> = BTreeMap::new();
        // `demos` counts per task and key: two tasks may share a key ("pick
        // up the red_block"), and one task's demos must not crowd out the
        // other's.
        let mut taken: BTreeMap<(String, String), usize> = BTreeMap::new();
        for s in samples {
            let task_key = (s.task.clone(), s.key.clone());
            if cfg
                .demos
                .is_some_and(|n| taken.get(&task_key).is_some_and(|&t| t >= n))
            {
                continue;
            }
            let list = by_key.entry(s.key.clone()).or_default();
            let pick = s.phase == Phase::Pick;
            let sides = match cfg.variant {
                Variant::PartAware => {
                    let Some(b) = intern(&s.part_b, &mut clouds) else {
                        continue;
                    };
                    let b = Side::Register {
                        source: Source::ObservedB,
                        target: b,
                        then: s.t_b,
                    };
                    let a = if pick {
                        Side::Known(s.t_a)
                    } else {
                        let Some(a) = intern(&s.part_a, &mut clouds) else {
                            continue;
                        };
                        Side::Register {
                            source: Source::ObservedA,
                            target: a,
                            then: s.t_a,
                        }
                    };
                    (a, b)
                }
                Variant::Whole => {
                    let Some(ab) = intern(&s.combined().0, &mut clouds) else {
                        continue;
                    };
                    let source_a = if pick {
                        // The gripper model in its own (TCP) frame.
                        let Some(g) = intern(&s.part_a, &mut clouds) else {
                            continue;
                        };
                        Source::Bank(g)
                    } else {
                        Source::ObservedA
                    };
                    let on = |source| Side::Register {
                        source,
                        target: ab,
                        then: Pose::identity(),
                    };
                    (on(source_a), on(Source::ObservedB))
                }
            };
            *taken.entry(task_key).or_default() += 1;
            list.push(Demo {
                sample: s,
                a: sides.0,
                b: sides.1,
            });
        }
        by_key.retain(|_, v| !v.is_empty());
        Self { by_key, clouds }
    }

    /// (step, object, placement) of a task, from its pick samples.
    pub fn steps_of(&self, task: &str) -> Vec<(u32, String, String)> {
        let mut out: BTreeMap<u32, (String, String)> = BTreeMap::new();
        for demos in self.by_key.values() {
            for d in demos
                .iter()
                .filter(|d| d.sample.task == task && d.sample.phase == Phase::Pick)
            {
                out.entry(d.sample.step)
                    .or_insert((d.sample.object.clone(), d.sample.placement.clone()));
            }
        }
        out.into_iter().map(|(k, (o, p))| (k, o, p)).collect()
    }

    /// Computes now what the registrations would compute on first use:
    /// every demo cloud's two levels, their normals, features and print. A
    /// server pays it once at start-up instead of on its first requests
    /// (a cold first request took 4x a warm one).
    pub fn prepare(&self, cfg: &PolicyConfig) {
        let r = &cfg.registration;
        self.clouds.par_iter().for_each(|c| {
            for k in [1, 2] {
                let level = c.level(k);
                level.normals();
                level.features(&r.fpfh, r.voxel);
                level.albedo();
            }
        });
    }

    /// The tasks the library holds.
    pub fn tasks(&self) -> Vec<String> {
        let mut t: Vec<String> = self
            .by_key
            .values()
            .flatten()
            .map(|d| d.sample.task.clone())
            .collect();
        t.sort();
        t.dedup();
        t
    }
}

/// One candidate demo's score for a key.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidate {
    /// The demo sample's episode id.
    pub demo: String,
    /// Mean fitness of the two parts (best seed each).
    pub fitness: f64,
    /// Mean ranking cost of the registered parts (registration score, the
    /// two-way truncated Chamfer distance in metres, plus `color_weight`
    /// times the albedo disagreement where parts carry a print; lower is
    /// better): what the demo is chosen on.
    pub score: f64,
}

/// One predicted (or refused) action.
#[derive(Clone, Debug)]
pub struct Prediction {
    pub step: u32,
    pub phase: Phase,
    pub key: String,
    /// Predicted TCP pose in the world frame; `None` when no confident action.
    pub tcp: Option<Pose>,
    pub fitness: f64,
    /// The chosen demo's episode id, and its index in the bank's list for `key`.
    pub demo: String,
    pub demo_index: Option<usize>,
    /// The registrations that gave the action: observed part a (or, for
    /// pick, the gripper) and the object onto the chosen demo's goal
    /// configuration.
    pub t_a: Option<Pose>,
    pub t_b: Option<Pose>,
    /// Every demo tried, in the bank's order.
    pub candidates: Vec<Candidate>,
    /// The expert's own keyframe pose, when the log holds one.
    pub expert: Option<Pose>,
    pub error: Option<String>,
    pub ms: f64,
    /// In a scene without labels, or where a label names several
    /// instances, the instances taken for the object and the placement,
    /// and the margin of that choice.
    pub choice: Option<crate::identity::Choice>,
}

impl Prediction {
    /// The row of the predictions file for this prediction of `episode`.
    pub fn record(&self, episode: &str, task: &str) -> mp_library::predictions::PredictionRecord {
        mp_library::predictions::PredictionRecord {
            episode: episode.to_owned(),
            task: task.to_owned(),
            step: self.step,
            phase: self.phase,
            key: self.key.clone(),
            tcp: self.tcp,
            fitness: self.fitness,
            demo: self.demo.clone(),
            expert: self.expert,
            message: self.error.clone(),
            object_instance: self.choice.as_ref().map(|c| c.object),
            placement_instance: self.choice.as_ref().map(|c| c.placement),
            choice_margin: self.choice.as_ref().map(|c| c.margin),
            candidates: self
                .candidates
                .iter()
                .map(|c| mp_library::predictions::DemoCandidate {
                    demo: c.demo.clone(),
                    fitness: c.fitness,
                    score: c.score,
                })
                .collect(),
        }
    }
}

/// A prediction that declines to act, saying why (a part out of view, no
/// demo for the key): the step stays in the output so a user sees it.
pub fn refusal(step: u32, phase: Phase, key: &str, why: String) -> Prediction {
    Prediction {
        step,
        phase,
        key: key.into(),
        tcp: None,
        fitness: 0.0,
        demo: String::new(),
        demo_index: None,
        t_a: None,
        t_b: None,
        candidates: Vec::new(),
        expert: None,
        error: Some(why),
        ms: 0.0,
        choice: None,
    }
}

/// The observed scene of one step, prepared.
struct Observed<'a> {
    a: &'a PreparedCloud,
    b: &'a PreparedCloud,
    /// The observed object scaled to a demo object's size, by that demo
    /// cloud's index (see `Scale`); only where the sizes differ.
    scaled: HashMap<usize, (PreparedCloud, Scale)>,
    /// The observed placement stretched to a demo placement's footprint,
    /// likewise (see `Footprint`).
    footprints: HashMap<usize, (PreparedCloud, Footprint)>,
    /// The observed object's centroid, world frame.
    object_centre: nalgebra::Vector3<f64>,
}

impl<'a> Observed<'a> {
    fn source(&'a self, bank: &'a DemoBank, source: Source) -> &'a PreparedCloud {
        match source {
            Source::ObservedA => self.a,
            Source::ObservedB => self.b,
            Source::Bank(i) => &bank.clouds[i],
        }
    }

    /// What is registered onto bank cloud `target` for `source`: the
    /// object scaled to that demo's size where it differs.
    fn source_for(&'a self, bank: &'a DemoBank, source: Source, target: usize) -> &'a PreparedCloud {
        match source {
            Source::ObservedB => self.scaled.get(&target).map(|(c, _)| c),
            Source::ObservedA => self.footprints.get(&target).map(|(c, _)| c),
            Source::Bank(_) => None,
        }
        .unwrap_or_else(|| self.source(bank, source))
    }

    /// The scale the observed object was registered at onto `target`.
    fn scale(&self, target: usize) -> Option<Scale> {
        self.scaled.get(&target).map(|(_, s)| *s)
    }
}

/// The observed object scaled about its foot (the centre of its base on
/// the table) by `factor`, its height's ratio to a demo object's. Copies
/// of one object differ in size (the mugs of one task by up to 20 %),
/// and a rigid fit of a smaller mug onto a larger one lines its body up
/// at some yaw and leaves its handle, the few percent of points that
/// decide the grasp, wherever that yaw puts it. Scaled, the handle meets
/// the handle; the grasp found on the scaled object is then scaled back
/// about the foot, which a resting object shares with its scaled copy,
/// so the motion of the object's foot frame (what place needs) is the
/// registration's own.
#[derive(Clone, Copy, Debug)]
struct Scale {
    factor: f64,
    foot: nalgebra::Vector3<f64>,
}

/// The observed placement stretched across the table (x, y about its
/// centroid) by `factor`, the ratio of its footprint's RMS radius to a
/// demo placement's, and up it by `factor_z`, their heights' ratio, where
/// that differs as `Scale` tells it (a copy scaled all over: the goal's
/// height on it scales too; without it, a 10 cm knife block 10 % smaller
/// put the knife 7 mm off on a 5 mm slot). Placements of one task differ
/// in footprint more than in height (policy-dev's peg fixtures by up to 20 % across,
/// all 5 cm tall), and a rigid fit of a smaller fixture onto a larger
/// one lines up the walls its cameras saw, which puts the hole half the
/// difference off: 3.8 mm on a 3 mm play. Stretched, the walls meet
/// around the hole; the place found on the stretched copy is then moved
/// back by where the stretch had put the placed object's centre. The
/// RMS radius of a view seen from above is within 2 % of the footprint's
/// across those recordings; the height (see `Scale`) does not see it.
#[derive(Clone, Copy, Debug)]
struct Footprint {
    factor: f64,
    centre: nalgebra::Vector3<f64>,
    /// The same up the table (1 where the heights match), about the
    /// placement's lowest point.
    factor_z: f64,
    foot_z: f64,
}

/// A placement is stretched only where the footprints differ by more
/// than this share (the RMS radius's own spread between views) and by
/// less than `SCALE_MAX`.
const FOOTPRINT_MIN: f64 = 0.03;

/// RMS distance of a cloud's points from its centroid across the table
/// (`frame` maps the stored points to the world).
fn footprint_radius(points: &[[f32; 3]], frame: &Pose) -> Option<(f64, nalgebra::Vector3<f64>)> {
    if points.is_empty() {
        return None;
    }
    let world: Vec<nalgebra::Point3<f64>> = points
        .iter()
        .map(|p| frame * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    let n = world.len() as f64;
    let c = world.iter().fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords) / n;
    let r2 = world
        .iter()
        .map(|p| (p.x - c.x).powi(2) + (p.y - c.y).powi(2))
        .sum::<f64>()
        / n;
    Some((r2.sqrt(), c))
}

fn footprint_to(observed: &PointCloud, target: &PreparedCloud) -> Option<Footprint> {
    let (r_o, centre) = footprint_radius(&observed.points, &Pose::identity())?;
    let (r_d, _) = footprint_radius(&target.raw().points, target.frame())?;
    let differs = |k: f64| (k - 1.0).abs() > FOOTPRINT_MIN && (k - 1.0).abs() < SCALE_MAX;
    let factor = if r_o > 0.0 && differs(r_d / r_o) {
        r_d / r_o
    } else {
        1.0
    };
    // A copy scaled all over differs in height too (the height of a
    // placement's goal on it with it): measured as `Scale` measures it.
    let (h_o, h_d) = (
        height(&observed.points, &Pose::identity()),
        height(&target.raw().points, target.frame()),
    );
    let factor_z = if h_o.min(h_d) >= SCALE_MIN_HEIGHT && differs(h_d / h_o) {
        h_d / h_o
    } else {
        1.0
    };
    let foot_z = observed
        .points
        .iter()
        .map(|p| p[2] as f64)
        .fold(f64::INFINITY, f64::min);
    (factor != 1.0 || factor_z != 1.0).then_some(Footprint {
        factor,
        centre,
        factor_z,
        foot_z,
    })
}

impl Footprint {
    fn apply(&self, c: &PointCloud) -> PointCloud {
        let about = nalgebra::Vector3::new(self.centre.x, self.centre.y, self.foot_z);
        stretch(c, &about, self.factor, self.factor_z)
    }

    /// An object motion found onto the stretched placement, onto the
    /// placement itself: shifted by where the stretch's inverse takes the
    /// moved object's centre `q`.
    fn unapply(&self, motion: &Pose, centre: &nalgebra::Vector3<f64>) -> Pose {
        let q = motion * nalgebra::Point3::from(*centre);
        let back = nalgebra::Vector3::new(
            self.centre.x + (q.x - self.centre.x) / self.factor - q.x,
            self.centre.y + (q.y - self.centre.y) / self.factor - q.y,
            self.foot_z + (q.z - self.foot_z) / self.factor_z - q.z,
        );
        nalgebra::Translation3::from(back) * motion
    }
}

/// An object is scaled only where both copies stand at least this tall
/// (metres): its height is measured to about a voxel, which on a smaller
/// part is more than the sizes differ by.
const SCALE_MIN_HEIGHT: f64 = 0.05;
/// ... and where their heights differ by more than this share, and by
/// less than `SCALE_MAX`: the same object in another rest is no copy.
const SCALE_MIN: f64 = 0.03;
const SCALE_MAX: f64 = 0.3;

/// A cloud's height (the extent of its points' world z).
fn height(points: &[[f32; 3]], frame: &Pose) -> f64 {
    let z = points
        .iter()
        .map(|p| (frame * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)).z);
    let (lo, hi) = z.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), z| {
        (lo.min(z), hi.max(z))
    });
    hi - lo
}

/// The scale that takes the observed object (world frame) to the size of
/// demo cloud `target`, where one applies (see `Scale`).
fn scale_to(observed: &PointCloud, target: &PreparedCloud) -> Option<Scale> {
    let h_o = height(&observed.points, &Pose::identity());
    let h_d = height(&target.raw().points, target.frame());
    let factor = h_d / h_o;
    let c = observed.centroid();
    let lowest = observed
        .points
        .iter()
        .map(|p| p[2] as f64)
        .fold(f64::INFINITY, f64::min);
    (h_o.min(h_d) >= SCALE_MIN_HEIGHT && (factor - 1.0).abs() > SCALE_MIN && (factor - 1.0).abs() < SCALE_MAX)
        .then_some(Scale {
            factor,
            foot: nalgebra::Vector3::new(c.x, c.y, lowest),
        })
}

/// `c` stretched about `about` by `across` in x and y and by `up` in z.
/// View hints are directions, and a stretch about a point keeps them.
fn stretch(c: &PointCloud, about: &nalgebra::Vector3<f64>, across: f64, up: f64) -> PointCloud {
    let k = nalgebra::Vector3::new(across, across, up);
    PointCloud {
        points: c
            .points
            .iter()
            .map(|p| {
                let q = nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let s = about + (q - about).component_mul(&k);
                [s.x as f32, s.y as f32, s.z as f32]
            })
            .collect(),
        ..c.clone()
    }
}

impl Scale {
    fn apply(&self, c: &PointCloud) -> PointCloud {
        stretch(c, &self.foot, self.factor, self.factor)
    }

    /// A pose found on the scaled object, back on the object itself.
    fn unapply(&self, p: &Pose) -> Pose {
        let mut out = *p;
        out.translation.vector = self.foot + (p.translation.vector - self.foot) / self.factor;
        out
    }
}

fn usable(d: &Demo, cfg: &PolicyConfig) -> bool {
    cfg.exclude_source
        .as_ref()
        .is_none_or(|h| *h != d.sample.source_hash)
}

/// Registrations by (source, bank cloud), best over the seeds.
type Cache = HashMap<(Source, usize), Registration>;

/// Registers every (source, target) pair that the first `demos` usable
/// demos of each key need and that is not cached yet, in parallel, in a
/// fixed order.
fn fill(bank: &DemoBank, keys: &[&str], demos: usize, obs: &Observed, cfg: &PolicyConfig, cache: &mut Cache) {
    let mut jobs: Vec<(Source, usize)> = Vec::new();
    for key in keys {
        for d in bank
            .by_key
            .get(*key)
            .into_iter()
            .flatten()
            .filter(|d| usable(d, cfg))
            .take(demos)
        {
            for side in [d.a, d.b] {
                if let Side::Register { source, target, .. } = side
                    && !cache.contains_key(&(source, target))
                    && !jobs.contains(&(source, target))
                {
                    jobs.push((source, target));
                }
            }
        }
    }
    let seeds: Vec<u64> = (0..cfg.seeds.max(1)).collect();
    // The gripper model (the whole variant's pick) sits in its TCP frame,
    // not on the table: no vertical is shared there.
    let floating = RegistrationConfig {
        up: None,
        ..cfg.registration.clone()
    };
    let object = RegistrationConfig {
        level_below: cfg.level_object_below,
        turns: cfg.object_turns,
        ..cfg.registration.clone()
    };
    let done: Vec<Registration> = jobs
        .par_iter()
        .map(|&(source, target)| {
            let rcfg = match source {
                Source::Bank(_) => &floating,
                Source::ObservedB => &object,
                Source::ObservedA => &cfg.registration,
            };
            let mut r = register_seeds(
                obs.source_for(bank, source, target),
                &bank.clouds[target],
                rcfg,
                &seeds,
            );
            // A stretched placement's pose is the stretched fit's, but it
            // is ranked as the placement itself fits under it: among demos,
            // one whose placement is the observed one's size is the better
            // witness, and a stretch fits any size alike.
            if source == Source::ObservedA && obs.footprints.contains_key(&target) {
                r.score = shape_score(obs.a, &bank.clouds[target], &r.transform, rcfg);
            }
            r
        })
        .collect();
    cache.extend(jobs.into_iter().zip(done));
}

/// The best demo for a key by mean registration score: (demo index, T̂_a, T̂_b, fitness, candidates).
fn best_match(
    bank: &DemoBank,
    key: &str,
    cache: &Cache,
    cfg: &PolicyConfig,
) -> Option<(usize, Pose, Pose, f64, Vec<Candidate>)> {
    let demos = bank.by_key.get(key)?;
    let resolve = |side: Side| -> Option<(Pose, Option<(f64, f64)>)> {
        let (pose, r) = side.estimate(cache)?;
        // A printed part's wrong turn fits the shape as well as the right
        // one; its print does not.
        let fit = r.map(|r| {
            let cost = r.score + cfg.registration.color_weight * r.color_disagreement.unwrap_or(0.0);
            (r.fitness, cost)
        });
        Some((pose, fit))
    };
    // Demos are ranked on the registration score, not on fitness: at 1.5
    // voxels a small part fits 0.95-1.0 under right and wrong poses alike.
    let mut best: Option<(usize, Pose, Pose, f64, f64)> = None;
    let mut candidates = Vec::new();
    for (i, d) in demos.iter().enumerate().filter(|(_, d)| usable(d, cfg)) {
        let (Some((ta, fa)), Some((tb, fb))) = (resolve(d.a), resolve(d.b)) else {
            continue;
        };
        let fits: Vec<(f64, f64)> = [fa, fb].into_iter().flatten().collect();
        let k = fits.len().max(1) as f64;
        let fit = fits.iter().map(|f| f.0).sum::<f64>() / k;
        let score = fits.iter().map(|f| f.1).sum::<f64>() / k;
        candidates.push(Candidate {
            demo: d.sample.episode.clone(),
            fitness: fit,
            score,
        });
        if best.as_ref().is_none_or(|b| score < b.4) {
            best = Some((i, ta, tb, fit, score));
        }
    }
    best.map(|(i, ta, tb, f, _)| (i, ta, tb, f, candidates))
}

/// Whether the key's best match so far is sure: its print agrees, and it
/// fits well (see `PolicyConfig::sure_fitness`; a small part's fit only
/// beside a second demo's) or another demo gives the same action (see
/// `same_action`). A key without demos has nothing to wait for.
fn sure(bank: &DemoBank, key: &str, cache: &Cache, cfg: &PolicyConfig, obs: &Observed) -> bool {
    let Some(demos) = bank.by_key.get(key) else {
        return true;
    };
    let Some((index, ..)) = best_match(bank, key, cache, cfg) else {
        return false;
    };
    let max_off = cfg.registration.multistart.above_color_disagreement;
    let registered = |d: &Demo| {
        [d.a, d.b].into_iter().filter_map(move |side| match side {
            Side::Known(_) => None,
            Side::Register { source, target, .. } => Some(cache.get(&(source, target))),
        })
    };
    let print_agrees = |d: &Demo| {
        registered(d).all(|r| r.is_some_and(|r| r.color_disagreement.is_none_or(|off| off <= max_off)))
    };
    let best = &demos[index];
    if !print_agrees(best) {
        return false;
    }
    // A fit alone is sure for a small part only once a second demo has
    // been registered too (whose better score would have won): at 1.5
    // voxels a small part fits 0.95-1.0 under right and wrong poses alike.
    let large = |side: Side| match side {
        Side::Known(_) => true,
        Side::Register { source, target, .. } => {
            obs.source_for(bank, source, target).level(1).points().len()
                >= cfg.registration.multistart.trust_agreeing_seeds_above
        }
    };
    // A key with one usable demo has no second to wait for.
    let usable_demos = demos.iter().filter(|d| usable(d, cfg)).count();
    let compared = demos
        .iter()
        .filter(|d| usable(d, cfg) && registered(d).all(|r| r.is_some()))
        .count()
        >= usable_demos.min(2);
    let fits = (compared || (large(best.a) && large(best.b)))
        && registered(best).all(|r| {
            r.is_some_and(|r| {
                r.fitness >= cfg.sure_fitness
                    || (r.seeds_agree_on_large && r.fitness >= cfg.sure_fitness_large)
            })
        });
    // Or a second demo agrees on the action: two demos recorded apart do
    // not share a wrong turn by chance.
    fits || action(best, cache, obs).is_some_and(|a| {
        demos
            .iter()
            .enumerate()
            .filter(|(i, d)| *i != index && usable(d, cfg) && print_agrees(d))
            .filter_map(|(_, d)| action(d, cache, obs))
            .any(|b| same_action(&a, &b, best.sample.phase, obs.b, cfg))
    })
}

/// Two demos' grasps within this (metres, degrees) are the same grasp.
const SAME_GRASP: (f64, f64) = (0.002, 2.0);

/// Share of the observed object's points that two motions must put in
/// the same place (within the RANSAC distance) to be the same motion.
const SAME_PLACE: f64 = 0.95;

/// Whether two demos' actions are the same: at pick, the same grasp; after
/// it, motions that put the observed object in the same place, up to the
/// object's own symmetry (a bottle turned about its axis is the same
/// bottle, though the two motions differ by centimetres and tens of
/// degrees).
fn same_action(a: &Pose, b: &Pose, phase: Phase, object: &PreparedCloud, cfg: &PolicyConfig) -> bool {
    if phase == Phase::Pick {
        let (t, r) = mp_library::pose::pose_error(a, b);
        return t <= SAME_GRASP.0 && r <= SAME_GRASP.1;
    }
    // The object's points are stored in its canonical frame.
    let level = object.level(1);
    let f = *object.frame();
    let turn = f.inverse() * b.inverse() * a * f;
    let d = cfg.registration.ransac.max_correspondence_distance;
    evaluate(level.points(), &level.tree, &turn, d).fitness >= SAME_PLACE
}

/// The action a demo's registrations give: the gripper's pose relative to
/// the object at pick (`T̂_b⁻¹ T̂_a`), the object's motion otherwise
/// (`T̂_a⁻¹ T̂_b`); `None` before both sides are registered.
fn action(d: &Demo, cache: &Cache, obs: &Observed) -> Option<Pose> {
    let (ta, tb) = (d.a.estimate(cache)?.0, d.b.estimate(cache)?.0);
    Some(if d.sample.phase == Phase::Pick {
        grasp(d, &ta, &tb, obs)
    } else {
        let motion = ta.inverse() * tb;
        match d.a {
            Side::Register {
                source: Source::ObservedA,
                target,
                ..
            } => obs
                .footprints
                .get(&target)
                .map_or(motion, |(_, f)| f.unapply(&motion, &obs.object_centre)),
            _ => motion,
        }
    })
}

/// The TCP pose at pick, `T̂_b⁻¹ T̂_a`, on the observed object itself
/// where it was registered scaled (see `Scale`).
fn grasp(d: &Demo, ta: &Pose, tb: &Pose, obs: &Observed) -> Pose {
    let p = tb.inverse() * ta;
    match d.b {
        Side::Register {
            source: Source::ObservedB,
            target,
            ..
        } => obs.scale(target).map_or(p, |s| s.unapply(&p)),
        _ => p,
    }
}

/// The observed parts of one step, as the policy saw them (world frame).
#[derive(Clone, Debug)]
pub struct StepScene {
    pub step: u32,
    pub object: (String, PointCloud),
    pub placement: (String, PointCloud),
}

/// What the policy made of one log.
#[derive(Clone, Debug)]
pub struct Episode {
    pub task: String,
    pub predictions: Vec<Prediction>,
    pub scenes: Vec<StepScene>,
    /// What was skipped while reading the log.
    pub warnings: Vec<String>,
    /// For a log without masks, how each step's scene was split.
    pub segmented: Vec<SegmentedStep>,
}

/// One step's scene split from geometry: what a viewer shows so that a
/// wrong split can be told from a wrong choice and a wrong registration.
#[derive(Clone, Debug)]
pub struct SegmentedStep {
    pub step: u32,
    pub instances: BTreeMap<u32, PointCloud>,
    /// The supporting plane's points and the gripper's own, removed.
    pub table: PointCloud,
    pub gripper: PointCloud,
}

/// The observed part `cloud`, resized (`fit`, `apply`) to each bank cloud
/// that a demo of `keys` registers `source` onto, where `fit` finds the
/// sizes differ (see `Scale`, `Footprint`); part-aware only.
fn resized<R>(
    bank: &DemoBank,
    keys: &[String],
    cfg: &PolicyConfig,
    source: Source,
    cloud: &PointCloud,
    fit: fn(&PointCloud, &PreparedCloud) -> Option<R>,
    apply: fn(&R, &PointCloud) -> PointCloud,
) -> HashMap<usize, (PreparedCloud, R)> {
    let mut out = HashMap::new();
    if cfg.variant != Variant::PartAware {
        return out;
    }
    let r = &cfg.registration;
    for d in keys.iter().filter_map(|k| bank.by_key.get(k)).flatten() {
        for side in [d.a, d.b] {
            if let Side::Register {
                source: s, target, ..
            } = side
                && s == source
                && !out.contains_key(&target)
                && let Some(f) = fit(cloud, &bank.clouds[target])
                && let Ok(c) =
                    PreparedCloud::canonical(&apply(&f, cloud), r.voxel, &r.normals, "observed part")
                        .map(PreparedCloud::with_view_hints)
            {
                out.insert(target, (c, f));
            }
        }
    }
    out
}

/// The policy on one step's observed object and placement clouds (world
/// frame): pick, preplace and place predictions, in that order.
pub fn predict_step(
    bank: &DemoBank,
    cfg: &PolicyConfig,
    step: u32,
    object: &str,
    placement: &str,
    observed_object: &PointCloud,
    observed_placement: &PointCloud,
) -> Vec<Prediction> {
    let phases = Phase::ALL;
    let keys = phases.map(|ph| mp_library::key_for(ph, object, placement));
    let r = &cfg.registration;
    let prep = |c: &PointCloud, name: &str| {
        PreparedCloud::canonical(c, r.voxel, &r.normals, "observed part")
            .map(PreparedCloud::with_view_hints)
            .map_err(|e| format!("the {name}'s cloud: {e}"))
    };
    let (obs_b, obs_a) = match (prep(observed_object, object), prep(observed_placement, placement)) {
        (Ok(b), Ok(a)) => (b, a),
        (Err(e), _) | (_, Err(e)) => {
            return phases
                .iter()
                .zip(&keys)
                .map(|(ph, k)| refusal(step, *ph, k, e.clone()))
                .collect();
        }
    };
    let scaled = resized(
        bank,
        &keys,
        cfg,
        Source::ObservedB,
        observed_object,
        scale_to,
        Scale::apply,
    );
    let footprints = resized(
        bank,
        &keys,
        cfg,
        Source::ObservedA,
        observed_placement,
        footprint_to,
        Footprint::apply,
    );
    let object_centre = observed_object.centroid();
    let obs = Observed {
        a: &obs_a,
        b: &obs_b,
        scaled,
        footprints,
        object_centre,
    };
    let mut cache = Cache::new();
    let started = Instant::now();
    let key_refs: Vec<&str> = keys.iter().map(String::as_str).collect();
    let most = key_refs
        .iter()
        .map(|k| {
            bank.by_key
                .get(*k)
                .map_or(0, |v| v.iter().filter(|d| usable(d, cfg)).count())
        })
        .max()
        .unwrap_or(0);
    let round = cfg.demos_per_round.unwrap_or(most).max(1);
    let mut demos = 0;
    while demos < most {
        demos += round;
        fill(bank, &key_refs, demos, &obs, cfg, &mut cache);
        if key_refs.iter().all(|k| sure(bank, k, &cache, cfg, &obs)) {
            break;
        }
    }
    let per_phase_ms = started.elapsed().as_secs_f64() * 1e3 / 3.0;
    // Where the placement was registered stretched, the shift that takes
    // the place's motion back onto the placement itself (see `Footprint`).
    // The preplace takes the place's shift: the stretch belongs to the
    // goal on the placement, and taken at the preplace's own height it
    // would scale the lift above the goal too (a rack read 6 % tall moved
    // the own benchmark's wine preplaces 8-9 mm down).
    let place_shift = phases
        .iter()
        .zip(&keys)
        .find(|(phase, _)| **phase == Phase::Place)
        .and_then(|(_, key)| {
            let (index, ta, tb, ..) = best_match(bank, key, &cache, cfg)?;
            let moved = action(&bank.by_key[key][index], &cache, &obs)?;
            Some(moved * (ta.inverse() * tb).inverse())
        });
    let mut out = Vec::new();
    let mut a_pick = None;
    for (i, (phase, key)) in phases.iter().zip(&keys).enumerate() {
        let Some((index, ta, tb, fit, candidates)) = best_match(bank, key, &cache, cfg) else {
            out.push(refusal(step, *phase, key, format!("no demo for '{key}'")));
            continue;
        };
        let tcp = if i == 0 {
            let p = grasp(&bank.by_key[key][index], &ta, &tb, &obs);
            a_pick = Some(p);
            Some(p)
        } else {
            // The object's motion as `action` gives it: onto the placement
            // itself where it was registered stretched (see `Footprint`),
            // by the place's shift at the preplace.
            let d = &bank.by_key[key][index];
            let motion = match (*phase, place_shift) {
                (Phase::Preplace, Some(shift)) => Some(shift * ta.inverse() * tb),
                _ => action(d, &cache, &obs),
            };
            a_pick.and_then(|p| motion.map(|m| m * p))
        };
        let confident = fit >= cfg.min_fitness;
        // A pose that is not finite is never an action, whatever its score.
        let finite = tcp.is_none_or(|p| finite_pose(&p)) && finite_pose(&ta) && finite_pose(&tb);
        out.push(Prediction {
            step,
            phase: *phase,
            key: key.clone(),
            tcp: tcp.filter(|_| confident && finite),
            fitness: fit,
            demo: bank.by_key[key][index].sample.episode.clone(),
            demo_index: Some(index),
            t_a: Some(ta),
            t_b: Some(tb),
            candidates,
            expert: None,
            error: if !finite {
                Some("the registration gave a pose that is not finite".into())
            } else if !confident {
                Some(format!(
                    "no confident action (fitness {fit:.2} < {})",
                    cfg.min_fitness
                ))
            } else if tcp.is_none() {
                Some("no pick to place from".into())
            } else {
                None
            },
            ms: per_phase_ms,
            choice: None,
        });
    }
    out
}

/// Every entry of the pose finite (a NaN from a degenerate input would
/// otherwise reach a robot).
fn finite_pose(p: &Pose) -> bool {
    p.translation
        .vector
        .iter()
        .chain(p.rotation.coords.iter())
        .all(|x| x.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::NormalConfig;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// A fixture 10 % smaller across than a demo's (the same height) is
    /// stretched by the ratio of the footprints, and a motion found onto
    /// the stretched copy, moved back, puts the object where the stretch's
    /// inverse puts it: at the same share of the way from the centroid.
    #[test]
    fn a_smaller_placement_is_stretched_to_the_demos_footprint_and_back() {
        let square = |half: f32| {
            let mut points = Vec::new();
            for i in 0..=20 {
                for j in 0..=20 {
                    let (x, y) = (-half + half * i as f32 / 10.0, -half + half * j as f32 / 10.0);
                    points.push([x + 0.2, y - 0.1, 0.08]);
                    points.push([x + 0.2, y - 0.1, 0.0]);
                }
            }
            PointCloud::from_points(points)
        };
        let (observed, demo) = (square(0.036), square(0.04));
        let target = PreparedCloud::canonical(&demo, 0.004, &NormalConfig::for_voxel(0.004), "demo").unwrap();
        let f = footprint_to(&observed, &target).expect("a 10 % smaller footprint is stretched");
        assert!((f.factor - 0.04 / 0.036).abs() < 1e-3, "{}", f.factor);
        assert!((f.centre.x - 0.2).abs() < 1e-6 && (f.centre.y + 0.1).abs() < 1e-6);
        let stretched = f.apply(&observed);
        let (r, _) = footprint_radius(&stretched.points, &Pose::identity()).unwrap();
        let (r_d, _) = footprint_radius(&demo.points, &Pose::identity()).unwrap();
        assert!((r - r_d).abs() < 1e-5, "{r} against {r_d}");
        assert!(
            stretched
                .points
                .iter()
                .zip(&observed.points)
                .all(|(a, b)| a[2] == b[2])
        );
        // An object at the origin moved to 2 cm beside the stretched copy's
        // centre lands 2 cm / factor beside the fixture's own.
        let motion = Pose::translation(0.22, -0.1, 0.05);
        let back = f.unapply(&motion, &nalgebra::Vector3::zeros());
        let expected = 0.2 + 0.02 / f.factor;
        assert!((back.translation.vector.x - expected).abs() < 1e-9, "{back}");
        assert!((back.translation.vector.y + 0.1).abs() < 1e-9);
        // The same size is left alone.
        assert!(footprint_to(&demo, &target).is_none());
        assert_eq!(f.factor_z, 1.0, "the heights match");
        // A copy smaller all over (7.2 cm tall against 8) is stretched up
        // the table too, about its foot.
        let low = PointCloud::from_points(observed.points.iter().map(|p| [p[0], p[1], p[2] * 0.9]).collect());
        let g = footprint_to(&low, &target).expect("stretched");
        assert!((g.factor_z - 1.0 / 0.9).abs() < 1e-3, "{}", g.factor_z);
        let up = g.unapply(&Pose::translation(0.2, -0.1, 0.05), &nalgebra::Vector3::zeros());
        assert!((up.translation.vector.z - 0.045).abs() < 1e-6, "{up}");
    }

    /// A bottle-like cylinder standing at (0.3, 0.1): motions that differ
    /// by a turn about its axis put it in the same place; a shift or a
    /// tilt does not. Grasps compare as poses.
    #[test]
    fn same_action_is_the_same_place_up_to_the_objects_symmetry() {
        let mut points = Vec::new();
        for k in 0..60 {
            for i in 0..90 {
                let a = i as f32 * std::f32::consts::TAU / 90.0;
                points.push([0.3 + 0.035 * a.cos(), 0.1 + 0.035 * a.sin(), k as f32 * 0.003]);
            }
        }
        let cloud = PointCloud {
            points,
            ..PointCloud::default()
        };
        let cfg = PolicyConfig::default();
        let r = &cfg.registration;
        let object = PreparedCloud::canonical(&cloud, r.voxel, &r.normals, "bottle").unwrap();
        let motion = Pose::from_parts(
            Translation3::new(0.1, -0.2, 0.05),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.4),
        );
        // A turn about the bottle's foot.
        let about_foot = |q: UnitQuaternion<f64>| {
            let c = Translation3::new(0.3, 0.1, 0.0);
            Pose::from_parts(c, q) * c.inverse()
        };
        for deg in [40.0f64, 90.0, 180.0] {
            let turned = motion
                * about_foot(UnitQuaternion::from_axis_angle(
                    &Vector3::z_axis(),
                    deg.to_radians(),
                ));
            assert!(
                same_action(&motion, &turned, Phase::Place, &object, &cfg),
                "{deg}° about the axis"
            );
            assert!(
                !same_action(&motion, &turned, Phase::Pick, &object, &cfg),
                "a grasp {deg}° off"
            );
        }
        let shifted =
            Pose::from_parts(Translation3::new(0.02, 0.0, 0.0), UnitQuaternion::identity()) * motion;
        assert!(
            !same_action(&motion, &shifted, Phase::Place, &object, &cfg),
            "2 cm apart"
        );
        let tilted = motion * about_foot(UnitQuaternion::from_euler_angles(0.5, 0.0, 0.0));
        assert!(
            !same_action(&motion, &tilted, Phase::Place, &object, &cfg),
            "tilted"
        );
        let nudged =
            Pose::from_parts(Translation3::new(0.001, 0.0, 0.0), UnitQuaternion::identity()) * motion;
        assert!(
            same_action(&motion, &nudged, Phase::Pick, &object, &cfg),
            "a grasp 1 mm off"
        );
    }
}
