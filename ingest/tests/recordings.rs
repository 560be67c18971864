//! Keyframes from recordings made by another simulator and writer
//! (`../shared/samples`, with their expected keyframes) and by ours.

use std::path::{Path, PathBuf};

use mp_datasets::session::{Options, generate};
use mp_ingest::{Origin, Profile, Session, keyframes};
use mp_library::pose::{from_row_major, pose_error};

fn samples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/samples")
}

/// One camera frame at the contract's 5 Hz.
const FRAME: f64 = 0.2;

fn pose_of(rows: &serde_json::Value) -> mp_library::Pose {
    let flat: Vec<f64> = rows
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    from_row_major(&flat.try_into().unwrap())
}

#[test]
fn foreign_samples_give_the_expected_keyframes() {
    let dir = samples();
    if !dir.exists() {
        eprintln!(
            "skipped: {} is absent (the other simulator's recordings beside the clone)",
            dir.display()
        );
        return;
    }
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("expected.json")).expect("../shared/samples/expected.json"),
    )
    .unwrap();
    let cases = [
        ("mug-on-plate.mcap", "mug-on-plate.mcap", None),
        (
            "duck-in-tray-profile.mcap",
            "duck-in-tray-profile.mcap",
            Some("duck-in-tray-profile.profile.toml"),
        ),
        ("stack-two-rosbag2", "stack-two-rosbag2", None),
    ];
    for (key, path, profile) in cases {
        let profile = profile.map_or_else(Profile::default, |p| Profile::load(&dir.join(p)).unwrap());
        let s = Session::open(&dir.join(path), &profile).unwrap();
        let e = &expected[key];
        assert_eq!(s.task.as_deref(), e["task"].as_str(), "{key}");
        assert_eq!(s.cameras.len(), 3, "{key}");
        assert!(s.cameras.iter().all(|c| c.info.is_some()), "{key}");
        let (steps, origin) = keyframes(&s, &profile).unwrap();
        assert_eq!(origin, Origin::Discovered);
        let want_steps = e["steps"].as_array().unwrap();
        assert_eq!(steps.len(), want_steps.len(), "{key}");
        let times: Vec<f64> = e["keyframe_times"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t[0].as_f64().unwrap())
            .collect();
        for (k, (st, want)) in steps.iter().zip(want_steps).enumerate() {
            for (j, kf) in [&st.pick, &st.preplace, &st.place].into_iter().enumerate() {
                let dt = (s.rel(kf.time) - times[3 * k + j]).abs();
                assert!(
                    dt <= FRAME,
                    "{key} step {} {}: {dt:.3} s off",
                    k + 1,
                    kf.phase.name()
                );
                let truth = pose_of(&want["keyframes_tcp_world"][kf.phase.name()]);
                let (te, re) = pose_error(&truth, &kf.tcp);
                assert!(
                    te < 0.005 && re < 2.0,
                    "{key} step {} {}: {te:.4} m, {re:.2}°",
                    k + 1,
                    kf.phase.name()
                );
            }
            // Labels name the step's parts.
            for part in ["object", "placement"] {
                let name = want[part].as_str().unwrap();
                assert!(s.labels.values().any(|l| l == name), "{key}: no label '{name}'");
            }
        }
    }
}

fn check_against_sidecar(path: &Path, sidecar: &Path, profile: &Profile, origin: Origin) {
    let truth = mp_datasets::truth::Truth::read(sidecar).unwrap();
    let s = Session::open(path, profile).unwrap();
    let (steps, got_origin) = keyframes(&s, profile).unwrap();
    assert_eq!(got_origin, origin, "{}", path.display());
    assert_eq!(steps.len(), truth.steps.len(), "{}", path.display());
    for (st, w) in steps.iter().zip(&truth.steps) {
        for kf in [&st.pick, &st.preplace, &st.place] {
            let k = &w.keyframes[kf.phase.name()];
            let dt = (s.rel(kf.time) - k.time).abs();
            assert!(
                dt <= FRAME,
                "{}: {} {dt:.3} s off",
                path.display(),
                kf.phase.name()
            );
            let want = mp_datasets::truth::pose(&k.tcp_world).unwrap();
            let (te, re) = pose_error(&want, &kf.tcp);
            assert!(
                te < 0.005 && re < 2.0,
                "{}: {} {te:.4} m {re:.2}°",
                path.display(),
                kf.phase.name()
            );
        }
    }
}

#[test]
fn our_sessions_round_trip_in_every_layout() {
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-recordings");
    let _ = std::fs::remove_dir_all(&out);
    let small = Options {
        cameras: 2,
        width: 128,
        height: 128,
        ..Options::default()
    };
    for name in mp_datasets::tasks::task_names() {
        let t = mp_datasets::tasks::task(name).unwrap();
        let p = generate(&t, 3, &small, &out).unwrap();
        check_against_sidecar(
            &p,
            &out.join(format!("{name}-0003.json")),
            &Profile::default(),
            Origin::Discovered,
        );
    }
    let t = mp_datasets::tasks::task("stack-blocks").unwrap();
    let opts = Options {
        profile: true,
        rosbag2: true,
        keyframes: true,
        mask16: true,
        depth_encoding: "32FC1".into(),
        color_encoding: "bgr8".into(),
        ..small.clone()
    };
    let p = generate(&t, 4, &opts, &out).unwrap();
    let profile = Profile::load(&out.join("stack-blocks-0004.profile.toml")).unwrap();
    check_against_sidecar(
        &p,
        &out.join("stack-blocks-0004.json"),
        &profile,
        Origin::Annotated,
    );
}

/// Uncompressed chunks (`ros2 bag record` without a preset) are walked in
/// place rather than through the mcap crate: the result must not change.
#[test]
fn uncompressed_chunks_read_like_compressed_ones() {
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-recordings-raw");
    let _ = std::fs::remove_dir_all(&out);
    let t = mp_datasets::tasks::task("plug-charger").unwrap();
    let small = Options {
        cameras: 2,
        width: 128,
        height: 128,
        ..Options::default()
    };
    let zstd = generate(&t, 5, &small, &out.join("zstd")).unwrap();
    let raw = generate(
        &t,
        5,
        &Options {
            uncompressed: true,
            ..small.clone()
        },
        &out.join("raw"),
    )
    .unwrap();
    assert!(std::fs::metadata(&raw).unwrap().len() > std::fs::metadata(&zstd).unwrap().len());
    let profile = Profile::default();
    let demo = |p: &Path| {
        let s = Session::open(p, &profile).unwrap();
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        mp_ingest::demos::demonstration(&s, &profile, None, "x", "x", 0).unwrap()
    };
    let (a, b) = (demo(&zstd), demo(&raw));
    assert_eq!(a.samples.len(), b.samples.len());
    for (x, y) in a.samples.iter().zip(&b.samples) {
        assert_eq!(x.key, y.key);
        assert_eq!(x.part_b.points, y.part_b.points);
        assert_eq!(x.part_a.points, y.part_a.points);
        assert_eq!(x.t_b, y.t_b);
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn bad_input_is_an_error_naming_the_file() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-recordings-bad");
    std::fs::create_dir_all(&dir).unwrap();
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"definitely not an mcap file").unwrap();
    let e = Session::open(&junk, &Profile::default()).err().unwrap();
    assert!(e.to_string().contains("junk.mcap"), "{e}");
    let empty = dir.join("emptybag");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(
        Session::open(&empty, &Profile::default())
            .err()
            .unwrap()
            .to_string()
            .contains("no .mcap")
    );
    // A recording cut in half: what was read is kept, with a warning (ours:
    // the foreign samples may be absent).
    let t = mp_datasets::tasks::task("phone-on-base").unwrap();
    let src = generate(&t, 11, &Options::default(), &dir.join("whole")).unwrap();
    let bytes = std::fs::read(&src).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let s = Session::open(&cut, &Profile::default()).unwrap();
    let kept: usize = s.channels.values().map(|c| c.count).sum();
    assert!(kept > 0);
    // The warning says how much was kept and up to when.
    let w = s
        .warnings
        .iter()
        .find(|w| w.contains("cut-off"))
        .expect("a warning about the cut");
    assert!(
        w.contains(&format!("kept {kept} messages")) && w.contains("up to t = "),
        "{w}"
    );
    // A profile with a typo is refused, naming the file.
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "wrold_frame = \"map\"\n").unwrap();
    assert!(
        Profile::load(&bad)
            .err()
            .unwrap()
            .to_string()
            .contains("bad.toml")
    );
}

/// Every task of our simulator: the right object and placement, and clouds
/// on the true surfaces (mean distance < 1.5 mm).
#[test]
fn demo_samples_name_the_right_parts_and_lie_on_the_true_surfaces() {
    use parry3d::math::Vec3;
    use parry3d::query::PointQuery;
    use parry3d::shape::TriMesh;

    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-recordings-demo");
    let _ = std::fs::remove_dir_all(&out);
    let opts = Options {
        cameras: 3,
        width: 320,
        height: 240,
        ..Options::default()
    };
    for name in mp_datasets::tasks::task_names() {
        let t = mp_datasets::tasks::task(name).unwrap();
        let p = generate(&t, 11, &opts, &out).unwrap();
        let truth = mp_datasets::truth::Truth::read(&out.join(format!("{name}-0011.json"))).unwrap();
        let profile = Profile::default();
        let s = Session::open(&p, &profile).unwrap();
        let demo = mp_ingest::demos::demonstration(&s, &profile, None, "x", "h", 0).unwrap();
        assert_eq!(demo.task, *name);
        for (k, st) in truth.steps.iter().enumerate() {
            let pick = demo
                .samples
                .iter()
                .find(|d| d.step == k as u32 + 1 && d.phase == mp_library::Phase::Pick)
                .unwrap();
            assert_eq!(pick.object, st.object, "{name} step {}", k + 1);
            assert_eq!(pick.placement, st.placement, "{name} step {}", k + 1);
        }
        // Step 1's object cloud against the object's mesh at its initial pose.
        let first = &demo.samples[0];
        let part = t.parts.iter().find(|p| p.name == first.object).unwrap();
        let pose = mp_datasets::truth::pose(&truth.initial_poses_world[&first.object]).unwrap();
        let verts: Vec<Vec3> = part
            .mesh
            .vertices
            .iter()
            .map(|v| {
                let q = pose * nalgebra::Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                Vec3::new(q.x as f32, q.y as f32, q.z as f32)
            })
            .collect();
        let surface = TriMesh::new(verts, part.mesh.triangles.clone()).unwrap();
        let cloud = &first.part_b;
        assert!(cloud.len() > 30, "{name}: {} points", cloud.len());
        let mean = cloud
            .points
            .iter()
            .map(|p| {
                let q = Vec3::new(p[0], p[1], p[2]);
                (surface.project_local_point(q, false).point - q).length() as f64
            })
            .sum::<f64>()
            / cloud.len() as f64;
        assert!(
            mean < 0.0015,
            "{name}: object cloud {:.2} mm from its surface",
            mean * 1e3
        );
    }
}

/// A bag recorded with rosbag2's sqlite3 storage (`ros2 bag record`'s
/// default before Iron), as a directory and as its bare `.db3` file, gives
/// the samples its MCAP gives; a damaged `.db3` is one error naming it.
#[test]
fn a_sqlite3_bag_reads_like_its_mcap() {
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-recordings-db3");
    let _ = std::fs::remove_dir_all(&out);
    let t = mp_datasets::tasks::task("stack-blocks").unwrap();
    let small = Options {
        cameras: 2,
        width: 128,
        height: 128,
        ..Options::default()
    };
    let mcap = generate(&t, 6, &small, &out).unwrap();
    let bag = out.join("stack-blocks-0006-bag");
    std::fs::create_dir_all(&bag).unwrap();
    let db3 = bag.join("stack-blocks-0006-bag_0.db3");
    mp_ingest::sqlite_bag::from_mcap(&std::fs::read(&mcap).unwrap(), &db3).unwrap();
    std::fs::write(
        bag.join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: sqlite3\n  relative_file_paths:\n    - stack-blocks-0006-bag_0.db3\n",
    )
    .unwrap();
    // `ros2 bag record --compression-format zstd --compression-mode file`,
    // and `... message`.
    let meta = |file: &str, mode: &str| {
        format!(
            "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: sqlite3\n  compression_format: zstd\n  compression_mode: {mode}\n  relative_file_paths:\n    - {file}\n"
        )
    };
    let filed = out.join("file-compressed");
    std::fs::create_dir_all(&filed).unwrap();
    let packed = zstd::stream::encode_all(&std::fs::read(&db3).unwrap()[..], 3).unwrap();
    std::fs::write(filed.join("b_0.db3.zstd"), packed).unwrap();
    std::fs::write(filed.join("metadata.yaml"), meta("b_0.db3.zstd", "FILE")).unwrap();
    let messaged = out.join("message-compressed");
    std::fs::create_dir_all(&messaged).unwrap();
    std::fs::copy(&db3, messaged.join("b_0.db3")).unwrap();
    {
        let db = rusqlite::Connection::open(messaged.join("b_0.db3")).unwrap();
        let rows: Vec<(i64, Vec<u8>)> = db
            .prepare("SELECT id, data FROM messages")
            .unwrap()
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
            .unwrap()
            .map(|r| r.unwrap())
            .collect();
        for (id, data) in rows {
            let packed = zstd::stream::encode_all(&data[..], 3).unwrap();
            db.execute("UPDATE messages SET data = ?1 WHERE id = ?2", (packed, id))
                .unwrap();
        }
    }
    std::fs::write(messaged.join("metadata.yaml"), meta("b_0.db3", "MESSAGE")).unwrap();
    let profile = Profile::default();
    let demo = |p: &Path| {
        let s = Session::open(p, &profile).unwrap();
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        mp_ingest::demos::demonstration(&s, &profile, None, "x", "x", 0).unwrap()
    };
    let want = demo(&mcap);
    assert!(!want.samples.is_empty());
    for got in [demo(&bag), demo(&db3), demo(&filed), demo(&messaged)] {
        assert_eq!(got.samples.len(), want.samples.len());
        for (x, y) in want.samples.iter().zip(&got.samples) {
            assert_eq!(x.key, y.key);
            assert_eq!(x.part_a.points, y.part_a.points);
            assert_eq!(x.part_b.points, y.part_b.points);
            assert_eq!((x.t_a, x.t_b), (y.t_a, y.t_b));
        }
    }
    // The temporary MCAP goes with the session.
    let s = Session::open(&bag, &profile).unwrap();
    let files = s.files.clone();
    assert!(files.iter().all(|f| f.exists() && f != &db3));
    drop(s);
    assert!(files.iter().all(|f| !f.exists()), "{files:?}");
    // Half a database is named, with its cause.
    let bytes = std::fs::read(&db3).unwrap();
    let cut = out.join("cut.db3");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let err = Session::open(&cut, &profile)
        .err()
        .expect("a cut bag fails")
        .to_string();
    assert!(err.contains("cut.db3") && err.contains("malformed"), "{err}");
}
