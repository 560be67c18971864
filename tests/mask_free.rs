//! Recordings without masks or labels (a robot's own bag): instances from
//! geometry and colour, roles from the demo's motion, identity in a new
//! scene by matching the demos' parts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mp_cli::infer_log;
use mp_datasets::session::{Options, generate};
use mp_infer::identity::{Look, choose};
use mp_infer::policy::{DemoBank, PolicyConfig};
use mp_ingest::demos::{DemoError, demonstration, role_names};
use mp_ingest::segment::Mode;
use mp_ingest::{Profile, Session};
use mp_library::pose::pose_error;
use mp_library::{DemoSample, Phase, PointCloud, Pose};

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("mask-free-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn record(task: &str, seed: u64, no_masks: bool, dir: &Path) -> PathBuf {
    let t = mp_datasets::tasks::task(task).unwrap();
    let opts = Options {
        no_masks,
        ..Options::default()
    };
    generate(&t, seed, &opts, dir).unwrap()
}

fn samples(log: &Path, profile: &Profile) -> Result<Vec<DemoSample>, DemoError> {
    let s = Session::open(log, profile).unwrap();
    let name = log.display().to_string();
    demonstration(&s, profile, None, &name, &name, 0).map(|d| d.samples)
}

fn centroid_gap(a: &PointCloud, b: &PointCloud) -> f64 {
    (a.centroid() - b.centroid()).norm()
}

/// The same episode with and without masks: each step's object and
/// placement are the same parts (their clouds' centres within 1 cm), and
/// the mask-free demo names them after the task and step.
#[test]
fn a_masked_and_a_mask_free_demo_agree_on_the_roles() {
    let dir = scratch("roles");
    for task in ["stack-blocks", "mug-on-coaster"] {
        let masked = samples(&record(task, 3, false, &dir.join("m")), &Profile::default()).unwrap();
        let bare = samples(&record(task, 3, true, &dir.join("n")), &Profile::default()).unwrap();
        assert_eq!(masked.len(), bare.len(), "{task}");
        for (m, b) in masked.iter().zip(&bare) {
            assert_eq!((m.step, m.phase), (b.step, b.phase));
            let (object, placement) = role_names(task, b.step as usize);
            assert_eq!((&b.object, &b.placement), (&object, &placement));
            assert!(
                centroid_gap(&m.part_b, &b.part_b) < 0.01,
                "{task} step {} object",
                m.step
            );
            if m.phase != Phase::Pick {
                assert!(
                    centroid_gap(&m.part_a, &b.part_a) < 0.01,
                    "{task} step {} placement",
                    m.step
                );
            }
            assert!((m.t_b.translation.vector - b.t_b.translation.vector).norm() < 1e-9);
        }
    }
}

/// A part of two colours, one resting on the other, splits without masks
/// as a cube standing on another does: a plug's dark cap on its grey body,
/// a bottle's label edge above its glass. The demo's motion joins them:
/// the pieces that went with the gripper are the object. Before, the
/// plug's object was its 51-point cap, its centre 16 mm from the whole
/// plug's (482 points with masks).
#[test]
fn pieces_the_demo_carried_together_are_one_object() {
    let dir = scratch("carried");
    for task in ["plug-charger", "stack-wine"] {
        let masked = samples(&record(task, 0, false, &dir.join("m")), &Profile::default()).unwrap();
        let bare = samples(&record(task, 0, true, &dir.join("n")), &Profile::default()).unwrap();
        assert_eq!(masked.len(), bare.len(), "{task}");
        let picks: Vec<_> = masked
            .iter()
            .zip(&bare)
            .filter(|(m, _)| m.phase == Phase::Pick)
            .collect();
        assert!(!picks.is_empty(), "{task}");
        for (m, b) in picks {
            let (nm, nb) = (m.part_b.len() as f64, b.part_b.len() as f64);
            assert!(
                centroid_gap(&m.part_b, &b.part_b) < 0.005 && (nb / nm - 1.0).abs() < 0.25,
                "{task} step {}: the mask-free object is {nb} points {:.1} mm from the masked one's ({nm} points)",
                m.step,
                centroid_gap(&m.part_b, &b.part_b) * 1e3
            );
        }
    }
}

/// A profile may name cameras without a mask; `--segment masks` on such a
/// recording says which camera lacks one.
#[test]
fn a_profile_without_masks_ingests_and_masks_required_fail_clearly() {
    let dir = scratch("profile");
    let log = record("phone-on-base", 5, true, &dir);
    let found = Session::open(&log, &Profile::default()).unwrap();
    assert!(!found.cameras.is_empty());
    let mut toml = String::new();
    for c in &found.cameras {
        assert!(c.topics.mask.is_none(), "{:?}", c.topics);
        toml.push_str(&format!(
            "[cameras.{}]\ncolor = \"{}\"\ndepth = \"{}\"\ninfo = \"{}\"\n",
            c.name, c.topics.color, c.topics.depth, c.topics.info
        ));
    }
    let path = dir.join("robot.toml");
    std::fs::write(&path, toml).unwrap();
    let profile = Profile::load(&path).unwrap();
    let got = samples(&log, &profile).unwrap();
    assert_eq!(got.len(), 3);
    let strict = Profile {
        segment: Some(Mode::Masks),
        ..profile
    };
    let err = samples(&log, &strict).unwrap_err().to_string();
    assert!(
        err.contains("records no instance mask") && err.contains(&found.cameras[0].name),
        "{err}"
    );
}

/// The generator's own profile for a mask-free recording (renamed topics,
/// no mask, no labels topic) ingests the recording it sits beside.
#[test]
fn a_generated_profile_without_masks_ingests_its_recording() {
    let dir = scratch("own-profile");
    let t = mp_datasets::tasks::task("phone-on-base").unwrap();
    let opts = Options {
        no_masks: true,
        profile: true,
        ..Options::default()
    };
    let log = generate(&t, 6, &opts, &dir).unwrap();
    let (profile, from) = Profile::for_recording(None, &log).unwrap();
    assert!(from.is_some(), "the recording's own profile is found");
    assert!(
        profile
            .cameras
            .as_ref()
            .is_some_and(|c| c.values().all(|t| t.mask.is_none()))
    );
    assert_eq!(samples(&log, &profile).unwrap().len(), 3);
}

/// The predictions for a mask-free test episode (seed 1000) of `task`
/// from one mask-free demo (seed 0), each within 1 cm and 10° of the
/// expert's, with the choice among instances each was made with.
fn mask_free_one_demo(task: &str) -> Vec<mp_infer::identity::Choice> {
    let dir = scratch(task);
    let demo = record(task, 0, true, &dir.join("demo"));
    let bank = DemoBank::new(
        samples(&demo, &Profile::default()).unwrap(),
        &PolicyConfig::default(),
    );
    let test = record(task, 1000, true, &dir.join("test"));
    let ep = infer_log(&test, &Profile::default(), &bank, &PolicyConfig::default(), None).unwrap();
    assert_eq!(ep.predictions.len(), 3);
    ep.predictions
        .iter()
        .map(|p| {
            let (Some(tcp), Some(expert)) = (p.tcp, p.expert) else {
                panic!("{:?} {:?}: {:?}", p.step, p.phase, p.error)
            };
            // Neither task's part is symmetric, so the plain error is the test.
            let (t, r) = pose_error(&expert, &tcp);
            assert!(t < 0.01 && r < 10.0, "{:?}: {:.1} mm {r:.1}°", p.phase, t * 1e3);
            p.choice.clone().expect("a choice among instances")
        })
        .collect()
}

/// One mask-free demo, one mask-free test episode: the policy finds the
/// object and placement among the instances (distractors included) and
/// predicts every keyframe within 1 cm and 10° of the expert's.
#[test]
fn a_mask_free_episode_is_predicted_from_a_mask_free_demo() {
    for c in mask_free_one_demo("mug-on-coaster") {
        assert!(c.margin > mp_infer::identity::MIN_MARGIN);
        assert_ne!(c.object, c.placement);
    }
}

/// A door in its frame: without masks one instance, in the demo as in a
/// new scene (their seam blends the two colours). The demo's motion parts
/// them: the door is what went with the gripper, and the frame with its
/// door closed is the placement. In the new scene the one instance is
/// both; before, a distractor was taken for the placement and the door
/// was put 38-47 cm off (the own benchmark's open-door tests).
#[test]
fn a_door_and_its_frame_seen_as_one_instance_are_told_apart_by_the_demo() {
    for c in mask_free_one_demo("open-door") {
        assert_eq!(c.object, c.placement, "{c:?}");
    }
}

/// A cube of side `side` at `(x, y)` on the table, as a camera above sees
/// it (top and sides), coloured `rgb`.
fn cube(x: f32, y: f32, side: f32, rgb: [u8; 3]) -> PointCloud {
    let s = 0.004;
    let n = (side / s).round() as i32;
    let mut pts = Vec::new();
    for i in 0..=n {
        for j in 0..=n {
            for k in 0..=n {
                if i == 0 || j == 0 || i == n || j == n || k == n {
                    pts.push([x + i as f32 * s, y + j as f32 * s, k as f32 * s]);
                }
            }
        }
    }
    let mut c = PointCloud::from_points(pts);
    c.colors = Some(vec![rgb; c.len()]);
    c
}

fn sample(phase: Phase, a: PointCloud, b: PointCloud) -> DemoSample {
    let (object, placement) = ("red block".to_owned(), "blue block".to_owned());
    DemoSample {
        episode: "demo-1".into(),
        task: "stack".into(),
        source: "demo.mcap".into(),
        source_hash: "demo".into(),
        step: 1,
        phase,
        key: mp_library::key_for(phase, &object, &placement),
        object,
        placement,
        part_a: a,
        part_b: b,
        t_a: Pose::identity(),
        t_b: Pose::identity(),
        voxel: 0.004,
        created_at_ms: 0,
        tool_version: "test".into(),
    }
}

/// The object is a 2.5 cm red cube and the placement a 4 cm blue one. In
/// a new scene a red cube of 4 cm (the object's shape and colour, another
/// size) is not taken for the object; two cubes alike are refused, both
/// named.
const RED: [u8; 3] = [200, 30, 30];
const BLUE: [u8; 3] = [30, 40, 200];

/// One demo of the stack: a 2.5 cm red cube onto a 4 cm blue one.
fn red_on_blue_bank() -> DemoBank {
    let demo_obj = cube(0.0, 0.0, 0.025, RED);
    let gripper = PointCloud::from_points(vec![[0.0, 0.0, 0.1]; 3]);
    DemoBank::new(
        vec![
            sample(Phase::Pick, gripper, demo_obj.clone()),
            sample(Phase::Place, cube(0.1, 0.0, 0.04, BLUE), demo_obj),
        ],
        &PolicyConfig::default(),
    )
}

/// A new scene: a 4 cm red cube (1), the 4 cm blue one (2), a 2.5 cm red
/// cube (3).
fn red_red_blue_scene() -> BTreeMap<u32, PointCloud> {
    [
        (1, cube(-0.2, 0.1, 0.04, RED)),
        (2, cube(0.15, -0.1, 0.04, BLUE)),
        (3, cube(0.0, 0.2, 0.025, RED)),
    ]
    .into_iter()
    .collect()
}

#[test]
fn a_distractor_of_the_objects_shape_at_another_size_is_not_chosen() {
    let (bank, scene) = (red_on_blue_bank(), red_red_blue_scene());
    let c = choose(&bank, "stack", 1, "red block", "blue block", &scene).unwrap();
    assert_eq!((c.object, c.placement), (3, 2), "{c:?}");
    assert!(c.margin > 0.3, "{c:?}");
    // A second small red cube: which is the object cannot be told.
    let mut twins = scene.clone();
    twins.insert(4, cube(0.2, 0.2, 0.025, RED));
    let err = choose(&bank, "stack", 1, "red block", "blue block", &twins)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("instances 3 and 4") || err.contains("instances 4 and 3"),
        "{err}"
    );
}

/// The same scene labelled by class: both red cubes "red block". The
/// label alone would give the lower id, the 4 cm cube; by look it is the
/// 2.5 cm one, and two alike are refused, both named. A label that names
/// one instance needs no look at all.
#[test]
fn a_label_naming_two_instances_is_resolved_by_look() {
    let (bank, scene) = (red_on_blue_bank(), red_red_blue_scene());
    let mut labels: BTreeMap<u32, String> = [(1, "red block"), (2, "blue block"), (3, "red block")]
        .map(|(i, n)| (i, n.to_owned()))
        .into();
    let by = |labels: &BTreeMap<u32, String>, scene: &BTreeMap<u32, PointCloud>| {
        mp_infer::identity::by_label(&bank, "stack", 1, "red block", "blue block", labels, scene)
    };
    let named = by(&labels, &scene).unwrap();
    assert_eq!((named.object, named.placement), (3, 2), "{named:?}");
    assert!(named.choice.is_some_and(|c| c.margin > 0.3));
    let mut twins = scene.clone();
    twins.insert(4, cube(0.2, 0.2, 0.025, RED));
    labels.insert(4, "red block".into());
    let err = by(&labels, &twins).unwrap_err().to_string();
    assert!(
        err.contains("instances 3 and 4") || err.contains("instances 4 and 3"),
        "{err}"
    );
    // One "red block" in view: it, unlooked at, whatever it looks like.
    labels.insert(1, "rock".into());
    labels.remove(&4);
    let named = by(&labels, &scene).unwrap();
    assert_eq!((named.object, named.placement, named.choice), (3, 2, None));
    labels.remove(&3);
    assert_eq!(
        by(&labels, &scene).unwrap_err().to_string(),
        "the red block is not in view"
    );
}

/// Where the demo's placement holds its object (a door split from its
/// frame by the demo's motion, the frame kept with its door closed), one
/// instance of a new scene is both; where the two merely stand close, no
/// one instance is taken for both, however like their sum it looks.
#[test]
fn one_instance_is_both_roles_only_where_the_demos_placement_held_its_object() {
    let (wood, grey) = ([180, 130, 80], [100, 100, 110]);
    let door = cube(0.0, 0.0, 0.04, wood);
    let mut frame = cube(0.044, 0.0, 0.04, grey);
    frame.extend(&door);
    let gripper = PointCloud::from_points(vec![[0.0, 0.0, 0.1]; 3]);
    let bank_of = |placement: &PointCloud| {
        DemoBank::new(
            vec![
                sample(Phase::Pick, gripper.clone(), door.clone()),
                sample(Phase::Place, placement.clone(), door.clone()),
            ],
            &PolicyConfig::default(),
        )
    };
    let mut whole = cube(0.2, 0.1, 0.04, wood);
    whole.extend(&cube(0.244, 0.1, 0.04, grey));
    let scene: BTreeMap<u32, PointCloud> = [(1, whole), (2, cube(-0.2, 0.0, 0.03, [30, 160, 40]))].into();
    let c = choose(&bank_of(&frame), "stack", 1, "red block", "blue block", &scene).unwrap();
    assert_eq!((c.object, c.placement), (1, 1), "{c:?}");
    // The same look, a millimetre over: a placement beside its object,
    // not holding it.
    let beside = frame.transformed(&Pose::translation(0.001, 0.0, 0.0));
    let c = choose(&bank_of(&beside), "stack", 1, "red block", "blue block", &scene);
    assert!(c.as_ref().is_ok_and(|c| c.object != c.placement), "{c:?}");
}

/// Two instances of a scene that could each be both roles (two doors in
/// their frames) are compared on one role's look: each such pair counts
/// its look twice (once per role), so the margin of the choice is half
/// their pairs' difference, the one look's.
#[test]
fn two_instances_each_both_roles_are_told_apart_by_one_roles_margin() {
    let (wood, grey) = ([180, 130, 80], [100, 100, 110]);
    let unit = |x: f32, side: f32| {
        let mut c = cube(x, 0.1, side, wood);
        c.extend(&cube(x + side + 0.004, 0.1, side, grey));
        c
    };
    let door = cube(0.0, 0.0, 0.04, wood);
    let mut frame = cube(0.044, 0.0, 0.04, grey);
    frame.extend(&door);
    let gripper = PointCloud::from_points(vec![[0.0, 0.0, 0.1]; 3]);
    let bank = DemoBank::new(
        vec![
            sample(Phase::Pick, gripper, door.clone()),
            sample(Phase::Place, frame.clone(), door),
        ],
        &PolicyConfig::default(),
    );
    let (same, larger) = (unit(0.2, 0.04), unit(-0.3, 0.044));
    let scene: BTreeMap<u32, PointCloud> = [(1, same.clone()), (2, larger.clone())].into();
    let c = choose(&bank, "stack", 1, "red block", "blue block", &scene).unwrap();
    assert_eq!((c.object, c.placement), (1, 1), "{c:?}");
    let demo = Look::of(&frame).unwrap();
    let cost = |x: &PointCloud| Look::of(x).unwrap().cost(&demo);
    let one_look = cost(&larger) - cost(&same);
    assert!(one_look > mp_infer::identity::MIN_MARGIN, "{one_look}");
    assert!(
        (c.margin - one_look).abs() < 1e-9,
        "margin {} against one look's {one_look}",
        c.margin
    );
}
