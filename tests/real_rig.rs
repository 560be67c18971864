//! The perception front end on sessions recorded the way a real rig records
//! them (`mp_datasets::defects`): miscalibrated extrinsics, masks that spill
//! over edges, flying pixels. Each defect is checked against the same
//! session recorded by a perfect rig, whose ground truth is the same.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mp_datasets::defects::Defects;
use mp_datasets::session::{Options, generate};
use mp_ingest::clouds::{FrontEnd, observe_with, views};
use mp_ingest::{Profile, Session};
use mp_library::{PointCloud, Pose};
use nalgebra::{Matrix4, Point3};

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("rig-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn record(task: &str, seed: u64, defects: Defects, dir: &Path) -> PathBuf {
    let t = mp_datasets::tasks::task(task).unwrap();
    let opts = Options {
        defects,
        ..Options::default()
    };
    generate(&t, seed, &opts, dir).unwrap()
}

/// The true world poses of the cameras, by name, from the sidecar.
fn true_cameras(log: &Path) -> BTreeMap<String, Pose> {
    let text = std::fs::read_to_string(log.with_extension("json")).unwrap();
    let truth: serde_json::Value = serde_json::from_str(&text).unwrap();
    truth["cameras"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let rows: Vec<Vec<f64>> = serde_json::from_value(c["pose_world"].clone()).unwrap();
            let m = Matrix4::from_fn(|i, j| rows[i][j]);
            let pose: Pose = nalgebra::try_convert(m).unwrap();
            (c["name"].as_str().unwrap().to_owned(), pose)
        })
        .collect()
}

/// Mean over camera pairs of how far apart the two cameras place the
/// table's centre, each from what it sees there (metres).
fn disagreement(views: &[mp_ingest::perception::View], truth: &BTreeMap<String, Pose>) -> f64 {
    let centre = Point3::new(0.0, 0.0, 0.05);
    let mut sum = 0.0;
    let mut n = 0;
    for (a, va) in views.iter().enumerate() {
        for vb in &views[a + 1..] {
            // Where each camera's recorded pose puts the centre it sees.
            let (ta, tb) = (truth[&va.camera], truth[&vb.camera]);
            let xa = va.pose * ta.inverse_transform_point(&centre);
            let xb = vb.pose * tb.inverse_transform_point(&centre);
            sum += (xa - xb).norm();
            n += 1;
        }
    }
    sum / n as f64
}

#[test]
fn miscalibrated_cameras_agree_after_alignment() {
    let dir = scratch("calib");
    let profile = Profile::default();
    let mut before = Vec::new();
    let mut after = Vec::new();
    for seed in 0..3 {
        let defects = Defects {
            calib_error: Some((0.002, 0.3)),
            ..Defects::default()
        };
        let log = record("stack-blocks", seed, defects, &dir);
        let truth = true_cameras(&log);
        let s = Session::open(&log, &profile).unwrap();
        let mut w = Vec::new();
        let mut v = views(&s, &profile, &[s.start + 100_000_000], &mut w).remove(0);
        assert_eq!(v.len(), 3, "three cameras decoded: {w:?}");
        before.push(disagreement(&v, &truth));
        assert!(mp_ingest::alignment::align(&mut v).is_some());
        after.push(disagreement(&v, &truth));
    }
    let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64 * 1e3;
    eprintln!(
        "disagreement: {:.2} mm before, {:.2} mm after",
        mean(&before),
        mean(&after)
    );
    assert!(
        mean(&after) < 0.5 * mean(&before),
        "cameras disagree by {:.2} mm before alignment and {:.2} mm after",
        mean(&before),
        mean(&after)
    );
}

/// Share of `cloud`'s points farther than `tol` from every point of `clean`.
fn stray_share(cloud: &PointCloud, clean: &PointCloud, tol: f32) -> f64 {
    let far = cloud
        .points
        .iter()
        .filter(|p| {
            clean
                .points
                .iter()
                .all(|q| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) > tol * tol)
        })
        .count();
    far as f64 / cloud.len().max(1) as f64
}

#[test]
fn spilled_and_flying_points_are_removed() {
    let dir = scratch("bleed");
    let profile = Profile::default();
    let clean_log = record("stack-blocks", 5, Defects::default(), &dir.join("clean"));
    let rig = Defects {
        mask_bleed: 1.5,
        flying_pixels: true,
        ..Defects::default()
    };
    let rig_log = record("stack-blocks", 5, rig, &dir.join("rig"));
    let clouds = |log: &Path, front: &FrontEnd| {
        let s = Session::open(log, &profile).unwrap();
        let mut w = Vec::new();
        observe_with(&s, &profile, &[s.start + 100_000_000], 0.004, front, &mut w).remove(0)
    };
    let clean = clouds(&clean_log, &FrontEnd::NONE);
    let raw = clouds(&rig_log, &FrontEnd::NONE);
    let cleaned = clouds(&rig_log, &FrontEnd::default());
    let (mut raw_stray, mut stray, mut kept, mut n) = (0.0, 0.0, 0.0, 0.0);
    for (id, c) in &clean {
        let (Some(r), Some(f)) = (raw.get(id), cleaned.get(id)) else {
            panic!("instance {id} lost")
        };
        raw_stray += stray_share(r, c, 0.008);
        stray += stray_share(f, c, 0.008);
        kept += f.len() as f64 / c.len() as f64;
        n += 1.0;
    }
    let (raw_stray, stray, kept) = (raw_stray / n, stray / n, kept / n);
    assert!(
        raw_stray > 0.02,
        "the defects add stray points ({:.1} %)",
        100.0 * raw_stray
    );
    assert!(
        stray < 0.3 * raw_stray,
        "stray points: {:.1} % raw, {:.1} % after the front end",
        100.0 * raw_stray,
        100.0 * stray
    );
    assert!(
        kept > 0.8,
        "the front end keeps {:.0} % of the clean points' count",
        100.0 * kept
    );
}

#[test]
fn calibrated_cameras_stay_calibrated() {
    let dir = scratch("calibrated");
    let profile = Profile::default();
    for seed in 0..2 {
        let log = record("put-plate", seed, Defects::default(), &dir);
        let truth = true_cameras(&log);
        let s = Session::open(&log, &profile).unwrap();
        let mut w = Vec::new();
        let mut v = views(&s, &profile, &[s.start + 100_000_000], &mut w).remove(0);
        let before = disagreement(&v, &truth);
        mp_ingest::alignment::align(&mut v);
        let after = disagreement(&v, &truth);
        assert!(before < 1e-9);
        assert!(
            after < 1e-3,
            "calibrated cameras pulled {:.2} mm apart",
            after * 1e3
        );
    }
}
