//! Generated sessions: reproducible to the byte, and geometrically true.

use mp_datasets::render::{Camera, Floor, Instance, SceneMesh};
use mp_datasets::session::{Options, generate};
use mp_datasets::tasks::{task, task_names};
use mp_library::Pose;
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::Vec3;
use parry3d::query::PointQuery;
use parry3d::shape::TriMesh;

fn small() -> Options {
    Options {
        cameras: 1,
        width: 128,
        height: 128,
        ..Options::default()
    }
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("mp-datasets-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn the_same_seed_gives_byte_identical_files() {
    let t = task("plug-charger").unwrap();
    let (a, b) = (tmp("a"), tmp("b"));
    let pa = generate(&t, 7, &small(), &a).unwrap();
    let pb = generate(&t, 7, &small(), &b).unwrap();
    assert_eq!(std::fs::read(&pa).unwrap(), std::fs::read(&pb).unwrap());
    let sidecar = |d: &std::path::Path| std::fs::read(d.join("plug-charger-0007.json")).unwrap();
    assert_eq!(sidecar(&a), sidecar(&b));
    // A different seed is a different episode.
    let pc = generate(&t, 8, &small(), &a).unwrap();
    assert_ne!(std::fs::read(&pa).unwrap(), std::fs::read(&pc).unwrap());
}

#[test]
fn every_task_and_layout_option_generates() {
    let out = tmp("all");
    for name in task_names() {
        let t = task(name).unwrap();
        let p = generate(&t, 1, &small(), &out).unwrap();
        assert!(std::fs::metadata(&p).unwrap().len() > 10_000, "{name}");
    }
    let t = task("stack-blocks").unwrap();
    let opts = Options {
        rosbag2: true,
        profile: true,
        ..small()
    };
    let dir = generate(&t, 2, &opts, &out).unwrap();
    assert!(dir.join("metadata.yaml").exists());
    assert!(out.join("stack-blocks-0002.profile.toml").exists());
    let bad = Options {
        cameras: 5,
        ..small()
    };
    assert!(generate(&t, 2, &bad, &out).is_err());
}

/// Deprojecting each noise-free mask pixel with K and the camera pose lands
/// on the surface of the instance the mask names.
#[test]
fn noise_free_masks_deproject_onto_the_true_surface() {
    for name in ["phone-on-base", "slide-roll", "open-door"] {
        let t = task(name).unwrap();
        let poses: Vec<Pose> = (0..t.parts.len())
            .map(|i| {
                Pose::from_parts(
                    Translation3::new(-0.12 + 0.24 * i as f64, 0.03 * i as f64, 0.0),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7 * i as f64 + 0.3),
                )
            })
            .collect();
        let inst: Vec<Instance<'_>> = t
            .parts
            .iter()
            .enumerate()
            .map(|(i, p)| Instance {
                mesh: &p.mesh,
                pose: poses[i],
                id: 10 + i as u16,
            })
            .collect();
        let scene = SceneMesh::with_floor(&inst, Floor::table());
        let cam = Camera::look_at("front", [0.6, -0.5, 0.5], [0.0, 0.0, 0.05], 320, 240, 58.0);
        let frame = scene.render(&cam, None);
        for (i, part) in t.parts.iter().enumerate() {
            let verts: Vec<Vec3> = part
                .mesh
                .vertices
                .iter()
                .map(|v| {
                    let p = poses[i] * Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                    Vec3::new(p.x as f32, p.y as f32, p.z as f32)
                })
                .collect();
            let surface = TriMesh::new(verts, part.mesh.triangles.clone()).unwrap();
            let (mut sum, mut n) = (0.0f64, 0usize);
            for v in 0..cam.height as usize {
                for u in 0..cam.width as usize {
                    let k = v * cam.width as usize + u;
                    if frame.mask[k] != 10 + i as u16 || frame.depth[k] <= 0.0 {
                        continue;
                    }
                    let z = frame.depth[k] as f64;
                    let pc = Vector3::new(
                        (u as f64 - cam.cx) / cam.fx * z,
                        (v as f64 - cam.cy) / cam.fy * z,
                        z,
                    );
                    let pw = cam.pose * Point3::from(pc);
                    let q = Vec3::new(pw.x as f32, pw.y as f32, pw.z as f32);
                    let proj = surface.project_local_point(q, false);
                    sum += (proj.point - q).length() as f64;
                    n += 1;
                }
            }
            assert!(n > 50, "{name}/{}: only {n} mask pixels", part.name);
            let mean = sum / n as f64;
            assert!(
                mean < 0.001,
                "{name}/{}: mean distance {:.3} mm",
                part.name,
                mean * 1e3
            );
        }
    }
}

/// `only_cameras` records a subset of the rig and nothing else changes:
/// the same episode (initial poses, expert steps, labels), and the kept
/// camera where the full rig has it; a name outside the rig is an error.
#[test]
fn a_subset_of_the_rig_records_the_same_episode() {
    use mp_datasets::truth::Truth;
    let t = task("stack-blocks").unwrap();
    let rig = Options {
        width: 128,
        height: 128,
        ..Options::default()
    };
    let one = Options {
        only_cameras: Some(vec!["left".into()]),
        ..rig.clone()
    };
    let (a, b) = (tmp("rig"), tmp("one"));
    generate(&t, 3, &rig, &a).unwrap();
    generate(&t, 3, &one, &b).unwrap();
    let read = |d: &std::path::Path| Truth::read(&d.join("stack-blocks-0003.json")).unwrap();
    let (full, left) = (read(&a), read(&b));
    assert_eq!(full.cameras.len(), 3);
    assert_eq!(left.cameras.len(), 1);
    assert_eq!(left.cameras[0].name, "left");
    let full_left = full.cameras.iter().find(|c| c.name == "left").unwrap();
    assert_eq!(left.cameras[0].pose_world, full_left.pose_world);
    assert_eq!(left.initial_poses_world, full.initial_poses_world);
    assert_eq!(left.labels, full.labels);
    assert_eq!(
        serde_json::to_string(&left.steps).unwrap(),
        serde_json::to_string(&full.steps).unwrap()
    );
    let bad = Options {
        only_cameras: Some(vec!["back".into()]),
        ..rig
    };
    assert!(generate(&t, 3, &bad, &tmp("bad")).is_err());
}

/// A session recorded as a robot's own bag: no mask topic on any camera
/// and no labels, everything else as with masks (the same colour and depth
/// messages), and the sidecar's labels kept as the ground truth.
#[test]
fn no_masks_records_no_mask_topics_and_no_labels() {
    let t = task("stack-blocks").unwrap();
    let (a, b) = (tmp("masked"), tmp("unmasked"));
    let three = Options {
        cameras: 3,
        ..small()
    };
    let masked = generate(&t, 3, &three, &a).unwrap();
    let bare = generate(
        &t,
        3,
        &Options {
            no_masks: true,
            ..three.clone()
        },
        &b,
    )
    .unwrap();
    let topics = |p: &std::path::Path| -> std::collections::BTreeMap<String, usize> {
        let bytes = std::fs::read(p).unwrap();
        let mut n = std::collections::BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            *n.entry(m.unwrap().channel.topic.clone()).or_default() += 1;
        }
        n
    };
    let (with, without) = (topics(&masked), topics(&bare));
    assert!(
        with.keys().filter(|k| k.ends_with("/mask")).count() == 3,
        "{with:?}"
    );
    assert!(with.contains_key("/labels"));
    assert!(
        without.keys().all(|k| !k.ends_with("/mask") && k != "/labels"),
        "{without:?}"
    );
    let kept: std::collections::BTreeMap<_, _> = with
        .iter()
        .filter(|(k, _)| !k.ends_with("/mask") && *k != "/labels")
        .map(|(k, v)| (k.clone(), *v))
        .collect();
    assert_eq!(kept, without, "everything else is recorded alike");
    let sidecar = std::fs::read_to_string(b.join("stack-blocks-0003.json")).unwrap();
    assert!(sidecar.contains("gripper"), "the sidecar keeps the labels");
    let both = Options {
        no_masks: true,
        profile: true,
        ..small()
    };
    let c = tmp("unmasked-profile");
    generate(&t, 3, &both, &c).unwrap();
    let profile = std::fs::read_to_string(c.join("stack-blocks-0003.profile.toml")).unwrap();
    assert!(profile.contains("[cameras."), "{profile}");
    assert!(
        !profile.contains("mask") && !profile.contains("labels_topic"),
        "{profile}"
    );
}
