//! The policy on another simulator's whole sessions (`../shared/policy-dev`,
//! and `../shared/policy-dev-stereo` recorded by its stereo-depth rig,
//! read in place, never copied into the repository): the failure modes its
//! physics scorer showed, checked against each episode's ground-truth
//! keyframes (`EPISODE.gt.json`). The scorer itself is not run here; these
//! are the pose errors that decided its outcomes. Skips, saying so, where
//! the folder is absent (a user's clone).

mod support;

use std::path::{Path, PathBuf};

use mp_cli::infer_log;
use mp_infer::policy::{DemoBank, PolicyConfig, Prediction};
use mp_ingest::Profile;
use mp_ingest::segment::Mode;
use mp_library::{Phase, Pose};
use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use support::{demo_samples_with, front_camera_only};

fn policy_dev() -> Option<PathBuf> {
    shared("policy-dev")
}

/// The same kind of sessions recorded by another simulator's stereo-depth
/// rig (`../shared/policy-dev-stereo`, four test episodes per task).
fn policy_dev_stereo() -> Option<PathBuf> {
    shared("policy-dev-stereo")
}

fn shared(name: &str) -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared")
        .join(name);
    if dir.join("episodes.csv").is_file() {
        Some(dir)
    } else {
        eprintln!(
            "skipped: {} is absent (the shared policy sessions)",
            dir.display()
        );
        None
    }
}

fn episode(dir: &Path, task: &str, name: &str) -> PathBuf {
    dir.join("episodes").join(task).join(format!("{name}.mcap"))
}

fn pose_of(v: &serde_json::Value) -> Pose {
    let m = |i: usize, j: usize| v[i][j].as_f64().unwrap();
    let r = Matrix3::new(
        m(0, 0),
        m(0, 1),
        m(0, 2),
        m(1, 0),
        m(1, 1),
        m(1, 2),
        m(2, 0),
        m(2, 1),
        m(2, 2),
    );
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Pose::from_parts(Translation3::new(m(0, 3), m(1, 3), m(2, 3)), q)
}

/// One test episode's predictions beside the expert's keyframes.
struct Run {
    name: String,
    predictions: Vec<Prediction>,
    expert: Vec<[Pose; 3]>,
}

impl Run {
    fn predicted(&self, step: u32, phase: Phase) -> Option<Pose> {
        self.predictions
            .iter()
            .find(|p| p.step == step && p.phase == phase)
            .and_then(|p| p.tcp)
    }

    fn expert(&self, step: u32, phase: Phase) -> Pose {
        let i = Phase::ALL.iter().position(|p| *p == phase).unwrap();
        self.expert[step as usize - 1][i]
    }
}

/// The policy on a task's eight test episodes with its first `demos` train
/// episodes as the library.
fn run(dir: &Path, task: &str, demos: usize) -> Vec<Run> {
    run_on(dir, task, demos, 8)
}

/// The same on the first `tests` test episodes.
fn run_on(dir: &Path, task: &str, demos: usize, tests: u32) -> Vec<Run> {
    run_with(dir, task, demos, tests, &Profile::default())
}

/// The same under `profile`, for the demos and the tests alike.
fn run_with(dir: &Path, task: &str, demos: usize, tests: u32, profile: &Profile) -> Vec<Run> {
    let train: Vec<PathBuf> = (600..600 + demos as u32)
        .map(|s| episode(dir, task, &format!("train-{s:04}")))
        .collect();
    let cfg = PolicyConfig::default();
    let bank = DemoBank::new(demo_samples_with(&train, profile), &cfg);
    (700..700 + tests)
        .map(|s| {
            let name = format!("test-{s:04}");
            let log = episode(dir, task, &name);
            let ep = infer_log(&log, profile, &bank, &cfg, None).unwrap();
            let gt: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(log.with_extension("gt.json")).unwrap())
                    .unwrap();
            let expert = gt["steps"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| {
                    let k = &s["keyframes"];
                    [pose_of(&k["pick"]), pose_of(&k["preplace"]), pose_of(&k["place"])]
                })
                .collect();
            Run {
                name,
                predictions: ep.predictions,
                expert,
            }
        })
        .collect()
}

/// Degrees between two poses' approach axes (TCP z): what a turn of a
/// symmetric part about the vertical leaves alone and a tipped grasp does not.
fn approach_deg(a: &Pose, b: &Pose) -> f64 {
    let z = Vector3::z();
    (a.rotation * z).angle(&(b.rotation * z)).to_degrees()
}

fn distance(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

/// A cube's 24 turns fit its view alike, and main took tipped ones: 3 of
/// 16 block picks came from the side (88-91° off the expert's approach,
/// 5 mm off), and the stack's second step, picking a block put down
/// tipped, missed it. With the vertical as a prior every block pick comes
/// from above, on the block's centre, in both tasks, from one demo.
#[test]
fn policy_dev_blocks_are_grasped_from_above_on_centre() {
    let Some(dir) = policy_dev() else { return };
    let mut bad = Vec::new();
    let mut n = 0;
    for task in ["block-on-block", "stack-two"] {
        for r in run(&dir, task, 1) {
            for step in 1..=r.expert.len() as u32 {
                n += 1;
                let e = r.expert(step, Phase::Pick);
                match r.predicted(step, Phase::Pick) {
                    Some(p) if approach_deg(&p, &e) < 10.0 && distance(&p, &e) < 0.003 => {}
                    Some(p) => bad.push(format!(
                        "{task}/{} step {step}: {:.1}° off the approach, {:.1} mm off",
                        r.name,
                        approach_deg(&p, &e),
                        distance(&p, &e) * 1e3
                    )),
                    None => bad.push(format!("{task}/{} step {step}: no pick", r.name)),
                }
            }
        }
    }
    assert_eq!(n, 24);
    assert!(bad.is_empty(), "{bad:#?}");
}

/// The mugs of one task differ in size by up to 20 %, and a rigid fit of
/// a smaller mug onto a demo's larger one lines the bodies up at a yaw
/// that leaves the handle, and so the grasp, 8-15 cm off: main grasped 1
/// of 8 handles from one demo and 4 of 8 from three. Scaled to each
/// demo's size, with the score's backward cap as wide as its forward one
/// (the demo's handle, turned away, then costs what it is off), every
/// grasp is within 1 cm of the expert's with three demos; with one, six
/// of eight were, seven with each camera's still frames fused, and all
/// eight once the demo's side that the observed cameras did not see no
/// longer outweighed the handle (`evaluate::Unseen`).
#[test]
fn policy_dev_mug_grasps_find_the_handle() {
    let Some(dir) = policy_dev() else { return };
    let near = |runs: &[Run]| {
        runs.iter()
            .filter(|r| {
                r.predicted(1, Phase::Pick)
                    .is_some_and(|p| distance(&p, &r.expert(1, Phase::Pick)) < 0.01)
            })
            .count()
    };
    let one = near(&run(&dir, "mug-on-plate", 1));
    let three = near(&run(&dir, "mug-on-plate", 3));
    eprintln!("mug grasps within 1 cm: {one}/8 from one demo, {three}/8 from three");
    assert_eq!(three, 8, "{three}/8 from three demos");
    assert_eq!(one, 8, "{one}/8 from one demo");
}

/// On another simulator's stereo rig a mug's body is noisier than its
/// handle is large: from one demo (train-0600) the wrong yaw won 2 of the
/// 4 grasps (test-0701 120 mm off, test-0703 150 mm), the body fitting as
/// well under it as under the right one. Deciding such rivals on the
/// points the two yaws disagree on (`TurnTest`) finds every handle.
#[test]
fn policy_dev_stereo_mug_grasps_find_the_handle_from_one_demo() {
    let Some(dir) = policy_dev_stereo() else { return };
    let runs = run_on(&dir, "mug-on-plate", 1, 4);
    let off: Vec<String> = runs
        .iter()
        .filter_map(|r| match r.predicted(1, Phase::Pick) {
            Some(p) if distance(&p, &r.expert(1, Phase::Pick)) < 0.01 => None,
            Some(p) => Some(format!(
                "{}: {:.0} mm off",
                r.name,
                distance(&p, &r.expert(1, Phase::Pick)) * 1e3
            )),
            None => Some(format!("{}: no pick", r.name)),
        })
        .collect();
    assert!(off.is_empty(), "grasps more than 1 cm from the expert's: {off:?}");
}

/// A stereo rig's fattened edges tip a small resting part's registration
/// by up to 13°, and a pick tipped with it grasps the part off its faces:
/// at a 10° levelling bound (`PolicyConfig::level_object_below`), a duck
/// was picked 10.8° off the expert's approach, and without masks the
/// same duck 12.9° off and stack-two's second block 7° off (it was
/// missed). Every pick of the first four test episodes from one demo, with
/// masks and with the scene segmented from geometry (the masks unused),
/// comes from within 2° of the expert's approach.
#[test]
fn policy_dev_stereo_small_parts_are_picked_level_with_and_without_masks() {
    let Some(dir) = policy_dev_stereo() else { return };
    let geometric = Profile::default().segmenting(Some(Mode::Geometric));
    let mut tipped = Vec::new();
    for (profile, how) in [(Profile::default(), "masks"), (geometric, "geometry")] {
        for task in ["duck-in-tray", "stack-two"] {
            for r in run_with(&dir, task, 1, 4, &profile) {
                for step in 1..=r.expert.len() as u32 {
                    let e = r.expert(step, Phase::Pick);
                    match r.predicted(step, Phase::Pick) {
                        Some(p) if approach_deg(&p, &e) <= 2.0 => {}
                        Some(p) => tipped.push(format!(
                            "{how} {task} {} step {step}: {:.1}°",
                            r.name,
                            approach_deg(&p, &e)
                        )),
                        None => tipped.push(format!("{how} {task} {} step {step}: no pick", r.name)),
                    }
                }
            }
        }
    }
    assert!(
        tipped.is_empty(),
        "picks tipped off the expert's approach: {tipped:?}"
    );
}

/// More demos are never worse: on the tasks with a 1 cm placement (the
/// blocks), the object lands where the expert put it (place TCP within
/// 5 mm, approach within 10°) at least as often with three demos as with
/// one, and every time with three (main: block-on-block's choice among
/// three demos put the block 4-12 cm off in one of 8).
#[test]
fn policy_dev_more_demos_place_blocks_no_worse() {
    let Some(dir) = policy_dev() else { return };
    let placed = |runs: &[Run]| {
        let mut ok = 0;
        let mut n = 0;
        for r in runs {
            for step in 1..=r.expert.len() as u32 {
                n += 1;
                let e = r.expert(step, Phase::Place);
                ok += r
                    .predicted(step, Phase::Place)
                    .is_some_and(|p| distance(&p, &e) < 0.005 && approach_deg(&p, &e) < 10.0)
                    as usize;
            }
        }
        (ok, n)
    };
    for task in ["block-on-block", "stack-two"] {
        let (one, n) = placed(&run(&dir, task, 1));
        let (three, _) = placed(&run(&dir, task, 3));
        eprintln!("{task}: places within 5 mm / 10°: {one}/{n} from one demo, {three}/{n} from three");
        assert!(
            three >= one,
            "{task}: {three}/{n} from three demos < {one}/{n} from one"
        );
        assert_eq!(three, n, "{task}: {three}/{n} from three demos");
    }
}

/// A 2 × 2 × 7 cm peg in a hole with 3 mm of play is held where the
/// fingers close, so the pick must be right across the peg (TCP y) and
/// square to it: turned by a few degrees, the fingers close on an edge
/// first and the peg moves. From one demo, main's picks were within
/// 0.4 mm across but 3.0-4.6° off in 4 of 8; with the still frames fused
/// (a per-pixel median over each camera's frames before the step) every
/// pick is within 0.5 mm across and 2° in rotation.
#[test]
fn policy_dev_peg_picks_are_square_and_centred() {
    let Some(dir) = policy_dev() else { return };
    // The peg's section is square and the fingers are alike: a quarter turn
    // about the approach (the peg's axis) is the same grasp.
    let turns: Vec<Pose> = (0..4)
        .map(|k| {
            Pose::from_parts(
                nalgebra::Translation3::identity(),
                nalgebra::UnitQuaternion::from_axis_angle(
                    &nalgebra::Vector3::z_axis(),
                    k as f64 * std::f64::consts::FRAC_PI_2,
                ),
            )
        })
        .collect();
    let mut bad = Vec::new();
    let runs = run(&dir, "peg-in-hole", 1);
    for r in &runs {
        let e = r.expert(1, Phase::Pick);
        let Some(p) = r.predicted(1, Phase::Pick) else {
            bad.push(format!("{}: no pick", r.name));
            continue;
        };
        let (d, turn) = turns
            .iter()
            .map(|q| {
                let e = e * q;
                let d = e.inverse() * p;
                (d, d.rotation.angle().to_degrees())
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        let across = d.translation.vector.y.abs() * 1e3;
        eprintln!("{}: {across:.2} mm across, {turn:.2}° turned", r.name);
        if across > 0.5 || turn > 2.0 {
            bad.push(format!(
                "{}: {across:.2} mm across the peg, {turn:.2}° turned",
                r.name
            ));
        }
    }
    assert_eq!(runs.len(), 8);
    assert!(bad.is_empty(), "{bad:#?}");
}

/// The peg's fixtures differ in footprint by up to 20 % (all 5 cm tall),
/// and a rigid fit of a smaller fixture onto a demo's larger one lines up
/// the walls its cameras saw, which put the hole half the difference
/// off: main's place from one demo was 3.9 mm across in one of 8, on
/// 3 mm of play. Stretched across the table to the demo's footprint (see
/// `Footprint` in `policy.rs`), every place is within 2 mm of the
/// expert's across the table, from one demo and from three.
#[test]
fn policy_dev_peg_is_put_over_the_hole() {
    let Some(dir) = policy_dev() else { return };
    let mut bad = Vec::new();
    for demos in [1, 3] {
        let runs = run(&dir, "peg-in-hole", demos);
        assert_eq!(runs.len(), 8);
        for r in &runs {
            let e = r.expert(1, Phase::Place);
            let Some(p) = r.predicted(1, Phase::Place) else {
                bad.push(format!("{} ({demos} demos): no place", r.name));
                continue;
            };
            let d = p.translation.vector - e.translation.vector;
            let across = d.x.hypot(d.y) * 1e3;
            eprintln!(
                "{} ({demos} demos): place {across:.2} mm across the table",
                r.name
            );
            if across > 2.0 {
                bad.push(format!("{} ({demos} demos): {across:.2} mm across", r.name));
            }
        }
    }
    assert!(bad.is_empty(), "{bad:#?}");
}

/// With the front camera alone, the hand that lingers after stack-two's
/// first release hides the next block from it (every frame of that
/// observation): the demo's second step is still the blue block onto the
/// red one, from the block as the first observation saw it (before, the
/// green block under the red one was taken for the object), and every test
/// episode's second pick is predicted on the blue block (before, one was
/// refused as not in view and the rest went to the green block).
#[test]
fn policy_dev_a_block_the_hand_hides_from_the_one_camera_is_found_where_it_was_seen() {
    let Some(dir) = policy_dev() else { return };
    let profile = front_camera_only();
    let demo = demo_samples_with(&[episode(&dir, "stack-two", "train-0600")], &profile);
    let objects: Vec<(u32, &str)> = demo
        .iter()
        .filter(|s| s.phase == Phase::Pick)
        .map(|s| (s.step, s.object.as_str()))
        .collect();
    assert_eq!(objects, [(1, "red_block"), (2, "blue_block")]);
    let runs = run_with(&dir, "stack-two", 1, 8, &profile);
    let mut off = Vec::new();
    for r in &runs {
        let e = r.expert(2, Phase::Pick);
        match r.predicted(2, Phase::Pick) {
            Some(p) if distance(&p, &e) <= 0.01 => {}
            Some(p) => off.push(format!("{}: {:.0} mm", r.name, distance(&p, &e) * 1e3)),
            None => off.push(format!("{}: none", r.name)),
        }
    }
    assert!(off.is_empty(), "second picks off the blue block: {off:?}");
}

/// A demo whose grasp holds a part no camera saw says so: the front camera
/// alone never sees the mug's handle (the TCP 4.5-5 cm from every point
/// seen of the mug), three cameras do.
#[test]
fn policy_dev_a_demo_grasping_what_no_camera_saw_is_warned_of() {
    let Some(dir) = policy_dev() else { return };
    let log = episode(&dir, "mug-on-plate", "train-0600");
    let warned = |profile: &Profile| {
        let s = mp_ingest::Session::open(&log, profile).unwrap();
        let demo = mp_ingest::demos::demonstration(&s, profile, None, "demo", "demo", 0).unwrap();
        demo.warnings
            .iter()
            .any(|w| w.contains("out of the cameras' view"))
    };
    assert!(
        warned(&front_camera_only()),
        "no warning with the front camera alone"
    );
    assert!(!warned(&Profile::default()), "a warning with three cameras");
}

/// Through the front camera alone, stack-two's red block after the first
/// release shows the camera another face than the demo's did: its best
/// fit onto the demo's swapped a face for another and tipped the block
/// 89-91° (test-0705, test-0706), so the blue block was put beside it. The
/// same fit stood upright competes now: test-0705's registers within 30°
/// of the vertical, and no test's red block registered upright before is
/// tipped now. (test-0706's stood-up fit scores worse than the slack
/// allows, and stays tipped.)
#[test]
fn policy_dev_a_block_seen_by_one_camera_is_registered_upright() {
    let Some(dir) = policy_dev() else { return };
    let mut tipped = Vec::new();
    for r in run_with(&dir, "stack-two", 1, 8, &front_camera_only()) {
        for p in r
            .predictions
            .iter()
            .filter(|p| p.step == 2 && p.phase == Phase::Place)
        {
            let t_a = p.t_a.expect("a placement registration");
            let tilt = (t_a.rotation * Vector3::z()).angle(&Vector3::z()).to_degrees();
            if tilt > 30.0 {
                tipped.push(r.name.clone());
            }
        }
    }
    assert_eq!(tipped, ["test-0706"], "red blocks registered tipped");
}

/// The same hidden block without masks: segmented from geometry through
/// the front camera alone, the demo's second object is the blue block as
/// the first observation saw it (its centre within 2 cm of the truth),
/// where it was the green block's 269 points before.
#[test]
fn policy_dev_a_block_the_hand_hides_is_found_without_masks_too() {
    let Some(dir) = policy_dev() else { return };
    let profile = front_camera_only().segmenting(Some(Mode::Geometric));
    let log = episode(&dir, "stack-two", "train-0600");
    let demo = demo_samples_with(std::slice::from_ref(&log), &profile);
    let pick = demo
        .iter()
        .find(|s| s.step == 2 && s.phase == Phase::Pick)
        .expect("a second step");
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(log.with_extension("gt.json")).unwrap()).unwrap();
    let blue = gt["objects"]
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["name"] == "blue_block")
        .map(|o| pose_of(&o["spec"]["pose"]))
        .unwrap();
    let off = (pick.part_b.centroid() - blue.translation.vector).norm();
    assert!(
        off < 0.02,
        "the second object is {:.1} cm from the blue block",
        off * 100.0
    );
}
