//! The Match Policy end to end: synthetic sessions → demo samples →
//! predictions, judged against the sessions' ground truth.

mod support;

use std::path::{Path, PathBuf};

use mp_cli::infer_log;
use mp_datasets::score::score;
use mp_datasets::session::{Options, generate};
use mp_infer::policy::{DemoBank, Episode, PolicyConfig, predict_step};
use mp_ingest::Profile;
use mp_library::pose::pose_error;
use mp_library::predictions::PredictionRecord;
use mp_library::{DemoSample, Pose};
use nalgebra::{Translation3, UnitQuaternion};
use support::demo_samples;

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("policy-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Records `n` episodes of `task` from `seed` on.
fn record(task: &str, n: u64, seed: u64, dir: &Path) -> Vec<PathBuf> {
    let t = mp_datasets::tasks::task(task).unwrap();
    (seed..seed + n)
        .map(|s| generate(&t, s, &Options::default(), dir).unwrap())
        .collect()
}

fn records(log: &Path, ep: &Episode) -> Vec<PredictionRecord> {
    let name = log.display().to_string();
    ep.predictions.iter().map(|p| p.record(&name, &ep.task)).collect()
}

/// The floors: with 10 demos, at least 95 % of keyframes within
/// 1 cm / 10° (symmetry-aware) on the reference tasks.
#[test]
fn reference_tasks_meet_their_floors() {
    let dir = scratch("floors");
    let mut report = Vec::new();
    for task in ["phone-on-base", "stack-wine", "slide-roll"] {
        let demos = record(task, 10, 0, &dir.join("demos"));
        let tests = record(task, 4, 1000, &dir.join("test"));
        let cfg = PolicyConfig::default();
        let bank = DemoBank::new(demo_samples(&demos), &cfg);
        let mut rows = Vec::new();
        for log in &tests {
            let ep = infer_log(log, &Profile::default(), &bank, &cfg, None).unwrap();
            rows.extend(records(log, &ep));
        }
        let scored = score(&rows, Some((0.01, 10.0))).unwrap();
        let ok = scored.iter().filter(|s| s.success).count();
        let rate = ok as f64 / scored.len() as f64;
        for s in scored.iter().filter(|s| !s.success) {
            eprintln!(
                "{task}: miss {} step {} {} {:?}",
                s.episode, s.step, s.phase, s.error
            );
        }
        report.push((task, ok, scored.len(), rate));
    }
    eprintln!("{report:?}");
    for (task, ok, n, rate) in report {
        assert!(rate >= 0.95, "{task}: {ok}/{n} within 1 cm / 10°");
    }
}

/// `n` demos of `task` and one test log, recorded under `name`, and the
/// policy in rounds of one demo (two seeds, to keep the tests short).
fn in_rounds_of_one(task: &str, n: u64, name: &str) -> (Vec<PathBuf>, Vec<PathBuf>, PolicyConfig) {
    let dir = scratch(name);
    let demos = record(task, n, 0, &dir.join("demos"));
    let test = record(task, 1, 700, &dir.join("test"));
    let cfg = PolicyConfig {
        seeds: 2,
        demos_per_round: Some(1),
        ..PolicyConfig::default()
    };
    (demos, test, cfg)
}

/// Demos go in rounds, and a sure match ends them: the run that stops
/// early has registered exactly the first demos of the exhaustive run,
/// with the same results, and chose the best of those. Where no fit is
/// sure, a second demo must agree first, so one round is never enough;
/// and every key here registers the phone, a small part, whose fit alone
/// is sure only beside a second demo's.
#[test]
fn a_sure_match_ends_the_demo_rounds() {
    let (demos, test, rounds) = in_rounds_of_one("phone-on-base", 4, "rounds");
    let all = PolicyConfig {
        demos_per_round: None,
        ..rounds.clone()
    };
    let no_fit_is_sure = PolicyConfig {
        sure_fitness: f64::INFINITY,
        sure_fitness_large: f64::INFINITY,
        ..rounds.clone()
    };
    let bank = DemoBank::new(demo_samples(&demos), &rounds);
    let run = |cfg: &PolicyConfig| {
        infer_log(&test[0], &Profile::default(), &bank, cfg, None)
            .unwrap()
            .predictions
    };
    let (early, full, late) = (run(&rounds), run(&all), run(&no_fit_is_sure));
    for ((e, f), l) in early.iter().zip(&full).zip(&late) {
        assert_eq!(f.candidates.len(), 4, "{}: every demo without rounds", f.phase);
        let m = l.candidates.len();
        assert!(m >= 2, "{}: one demo cannot agree with another, saw {m}", l.phase);
        assert_eq!(
            l.candidates[..],
            f.candidates[..m],
            "{}: the same registrations",
            l.phase
        );
        let n = e.candidates.len();
        assert!(
            n >= 2,
            "{}: a small part's fit waits for a second demo, saw {n}",
            e.phase
        );
        assert!(
            n < 4,
            "{}: a sure first match should end the rounds, saw {n}",
            e.phase
        );
        assert_eq!(
            e.candidates[..],
            f.candidates[..n],
            "{}: the same registrations",
            e.phase
        );
        let best = (0..n)
            .min_by(|&i, &j| f.candidates[i].score.total_cmp(&f.candidates[j].score))
            .unwrap();
        assert_eq!(
            e.demo_index,
            Some(best),
            "{}: the best of the demos seen",
            e.phase
        );
    }
}

/// A large part that fits its first demo well ends the rounds there: the
/// door and its frame are large, so one demo's sure fit is enough, where
/// a small part would wait for a second.
#[test]
fn a_large_parts_sure_fit_ends_the_rounds_at_the_first_demo() {
    let (demos, test, cfg) = in_rounds_of_one("open-door", 2, "rounds-large");
    let bank = DemoBank::new(demo_samples(&demos), &cfg);
    let predictions = infer_log(&test[0], &Profile::default(), &bank, &cfg, None)
        .unwrap()
        .predictions;
    assert!(!predictions.is_empty());
    for p in &predictions {
        assert_eq!(
            p.candidates.len(),
            1,
            "{}: a sure first fit of large parts ends the rounds (fitness {:.3})",
            p.phase,
            p.fitness
        );
        assert!(p.tcp.is_some(), "{}: an action", p.phase);
    }
}

fn moved(g: &Pose, c: &mp_library::PointCloud) -> mp_library::PointCloud {
    c.transformed(g)
}

/// Within 1 mm and 1°: canonical frames make the registrations follow a
/// moved cloud to rounding, but the engine chooses between refinements
/// (colored or symmetric, kept or not) on score thresholds, and rounding
/// can tip one of those choices, which moves the result by a fraction of
/// a degree.
fn close(a: &Pose, b: &Pose, what: &str) {
    let (t, r) = pose_error(a, b);
    assert!(t < 1e-3 && r < 1.0, "{what}: {:.2} mm {:.2}°", t * 1e3, r);
}

/// The paper's properties: the action follows the observed scene
/// (bi-equivariance) and ignores where the demo happened (invariance).
#[test]
fn predictions_follow_the_scene_and_ignore_the_demos_pose() {
    let dir = scratch("symmetry");
    let demos = record("phone-on-base", 1, 0, &dir.join("demos"));
    let test = record("phone-on-base", 1, 500, &dir.join("test"));
    let cfg = PolicyConfig {
        seeds: 2,
        ..PolicyConfig::default()
    };
    let samples = demo_samples(&demos);
    let bank = DemoBank::new(samples.clone(), &cfg);
    let ep = infer_log(&test[0], &Profile::default(), &bank, &cfg, None).unwrap();
    let scene = &ep.scenes[0];
    let base = predict_step(
        &bank,
        &cfg,
        1,
        &scene.object.0,
        &scene.placement.0,
        &scene.object.1,
        &scene.placement.1,
    );
    assert_eq!(base.len(), 3);
    let g = Pose::from_parts(
        Translation3::new(0.23, -0.11, 0.05),
        UnitQuaternion::from_euler_angles(0.0, 0.0, 1.1),
    );

    // Moving the observed scene by g moves every predicted pose by g.
    let after = predict_step(
        &bank,
        &cfg,
        1,
        &scene.object.0,
        &scene.placement.0,
        &moved(&g, &scene.object.1),
        &moved(&g, &scene.placement.1),
    );
    for (p, q) in base.iter().zip(&after) {
        close(
            &(g * p.tcp.unwrap()),
            &q.tcp.unwrap(),
            &format!("moved scene, {}", p.phase),
        );
    }

    // Moving the demo's scene by h changes nothing.
    let h = Pose::from_parts(
        Translation3::new(-0.3, 0.2, 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, -2.0),
    );
    let shifted: Vec<DemoSample> = samples
        .iter()
        .map(|s| {
            let mut s = s.clone();
            if s.phase == mp_library::Phase::Pick {
                s.part_b = moved(&h, &s.part_b);
                s.t_a = h * s.t_a;
            } else {
                s.part_a = moved(&h, &s.part_a);
                s.part_b = moved(&h, &s.part_b);
                s.t_b = h * s.t_b * h.inverse();
            }
            s
        })
        .collect();
    let bank2 = DemoBank::new(shifted, &cfg);
    let again = predict_step(
        &bank2,
        &cfg,
        1,
        &scene.object.0,
        &scene.placement.0,
        &scene.object.1,
        &scene.placement.1,
    );
    for (p, q) in base.iter().zip(&again) {
        close(
            &p.tcp.unwrap(),
            &q.tcp.unwrap(),
            &format!("moved demo, {}", p.phase),
        );
    }
}

/// Bad logs give a per-episode error naming the cause; the others go on.
#[test]
fn bad_logs_get_their_own_errors() {
    let dir = scratch("bad");
    let demos = record("phone-on-base", 1, 0, &dir.join("demos"));
    let cfg = PolicyConfig {
        seeds: 1,
        ..PolicyConfig::default()
    };
    let bank = DemoBank::new(demo_samples(&demos), &cfg);
    let profile = Profile::default();

    let other = record("plug-charger", 1, 7, &dir.join("other"));
    let e = infer_log(&other[0], &profile, &bank, &cfg, None).unwrap_err();
    assert!(
        e.contains("plug-charger") && e.contains("not in the library"),
        "{e}"
    );

    // Forced onto a task whose objects are not in the scene.
    let ep = infer_log(&other[0], &profile, &bank, &cfg, Some("phone-on-base")).unwrap();
    assert_eq!(ep.predictions.len(), 3);
    for p in &ep.predictions {
        assert!(p.tcp.is_none());
        assert!(
            p.error.as_deref().is_some_and(|e| e.contains("not in view")),
            "{:?}",
            p.error
        );
    }

    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    let e = infer_log(&junk, &profile, &bank, &cfg, None).unwrap_err();
    assert!(e.contains("junk.mcap"), "{e}");

    // An empty observed cloud is a refusal, not a panic.
    let empty = mp_library::PointCloud::default();
    let s = &bank.by_key.values().next().unwrap()[0].sample;
    let preds = predict_step(&bank, &cfg, 1, &s.object, &s.placement, &empty, &s.part_a);
    assert!(preds.iter().all(|p| p.tcp.is_none() && p.error.is_some()));

    // And a good log right after still works.
    let good = record("phone-on-base", 1, 300, &dir.join("test"));
    let ep = infer_log(&good[0], &profile, &bank, &cfg, None).unwrap();
    assert!(
        ep.predictions.iter().all(|p| p.tcp.is_some()),
        "{:?}",
        ep.predictions
    );
    assert!(ep.warnings.is_empty(), "{:?}", ep.warnings);

    // A log cut short (still being copied) says so in the episode's
    // warnings, whatever it could still predict.
    let bytes = std::fs::read(&good[0]).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let ep = infer_log(&cut, &profile, &bank, &cfg, None).unwrap();
    assert!(
        ep.warnings
            .iter()
            .any(|w| w.contains("cut.mcap") && w.contains("cut-off")),
        "{:?}",
        ep.warnings
    );
}

/// Every prediction of episode `seed` within `metres` and `degrees` of
/// the expert's keyframe (a plain error: these tasks' parts are not
/// symmetric).
fn near_the_expert(ep: &Episode, seed: u64, metres: f64, degrees: f64) {
    for p in &ep.predictions {
        let (Some(tcp), Some(expert)) = (p.tcp, p.expert) else {
            panic!("{seed} {:?}: {:?}", p.phase, p.error)
        };
        let (dt, dr) = pose_error(&expert, &tcp);
        assert!(
            dt < metres && dr < degrees,
            "{seed} {:?}: {:.1} mm {dr:.1}°",
            p.phase,
            dt * 1e3
        );
    }
}

/// A segmenter that labels by class names a second instance "mug" too
/// (`Options::class_labels`: the first distractor). The object is then
/// told by its look against the demo's, whichever id is lower: each test
/// episode's keyframes are within 1 cm and 10° of the expert's, the choice
/// is written beside them, and in some episode the object is not the
/// lowest id with its label (where taking the first label found grasped
/// the distractor).
#[test]
fn a_label_shared_by_two_instances_is_told_by_look() {
    let dir = scratch("class-labels");
    let t = mp_datasets::tasks::task("mug-on-coaster").unwrap();
    let demo = generate(&t, 0, &Options::default(), &dir.join("demo")).unwrap();
    let cfg = PolicyConfig::default();
    let bank = DemoBank::new(demo_samples(&[demo]), &cfg);
    let opts = Options {
        class_labels: true,
        ..Options::default()
    };
    let mut not_first = 0;
    for seed in 1000..1004 {
        let log = generate(&t, seed, &opts, &dir.join("test")).unwrap();
        let session = mp_ingest::Session::open(&log, &Profile::default()).unwrap();
        let mugs: Vec<u32> = session
            .labels
            .iter()
            .filter(|(_, n)| *n == "mug")
            .map(|(id, _)| *id)
            .collect();
        assert_eq!(mugs.len(), 2, "{seed}: {:?}", session.labels);
        let ep = infer_log(&log, &Profile::default(), &bank, &cfg, None).unwrap();
        assert_eq!(ep.predictions.len(), 3, "{seed}");
        near_the_expert(&ep, seed, 0.01, 10.0);
        for p in &ep.predictions {
            let c = p
                .choice
                .as_ref()
                .expect("the choice written beside the prediction");
            assert!(
                mugs.contains(&c.object) && c.margin > mp_infer::identity::MIN_MARGIN,
                "{c:?}"
            );
        }
        not_first += usize::from(ep.predictions[0].choice.as_ref().map(|c| c.object) != Some(mugs[0]));
    }
    assert!(
        not_first > 0,
        "every object had the lowest id: the test would not see a first-found label"
    );
}

/// realsense-ros without `align_depth.enable`: depth from its own camera
/// 15 mm beside the colour one, on `depth/image_rect_raw` with its own
/// CameraInfo (`Options::unaligned_depth`). Registered to the colour
/// camera when decoded, demos and tests alike, every keyframe is within
/// 5 mm and 3° of the expert's, the tests' depth compressed as
/// image_transport records it. Read as if it were aligned, every camera
/// was skipped (its depth another size than its mask).
#[test]
fn depth_in_its_own_cameras_frame_is_registered_to_the_colour() {
    let dir = scratch("unaligned");
    let t = mp_datasets::tasks::task("phone-on-base").unwrap();
    let opts = Options {
        unaligned_depth: true,
        ..Options::default()
    };
    let demo = generate(&t, 0, &opts, &dir.join("demo")).unwrap();
    let session = mp_ingest::Session::open(&demo, &Profile::default()).unwrap();
    assert_eq!(session.cameras.len(), 3);
    for cam in &session.cameras {
        assert!(
            cam.topics.depth.ends_with("/depth/image_rect_raw"),
            "{:?}",
            cam.topics
        );
        let (Some(d), Some(c)) = (&cam.depth_info, &cam.info) else {
            panic!("{}: both cameras' CameraInfo", cam.name)
        };
        // Another size and focal length than the colour's, as a D435's.
        assert!(d.width < c.width && d.k[0] < c.k[0], "{d:?} {c:?}");
    }
    let cfg = PolicyConfig::default();
    let bank = DemoBank::new(demo_samples(&[demo]), &cfg);
    // The tests as image_transport records them, the depth on
    // `depth/image_rect_raw/compressedDepth`.
    let compressed = Options {
        compressed: true,
        ..opts.clone()
    };
    for seed in 100..102 {
        let log = generate(&t, seed, &compressed, &dir.join("test")).unwrap();
        let session = mp_ingest::Session::open(&log, &Profile::default()).unwrap();
        assert!(
            session.cameras.iter().all(
                |c| c.topics.depth.ends_with("/depth/image_rect_raw/compressedDepth")
                    && c.depth_info.is_some()
            ),
            "{:?}",
            session.cameras.iter().map(|c| &c.topics).collect::<Vec<_>>()
        );
        let ep = infer_log(&log, &Profile::default(), &bank, &cfg, None).unwrap();
        assert_eq!(ep.predictions.len(), 3);
        near_the_expert(&ep, seed, 0.005, 3.0);
    }
}
