//! Real sensor frames without masks: three Kinect frames of a laptop and a
//! box standing side by side on a carpet (PCL's test data, in
//! `../shared/real-frames`), packed as a session (`mp-datasets
//! pack-frames`) and segmented from geometry. Skipped, with a message,
//! where that directory is absent (a user's clone).

use std::path::{Path, PathBuf};

use mp_datasets::frames::{Intrinsics, pack, points, read_frame};
use mp_infer::identity::Look;
use mp_ingest::clouds::observe_split;
use mp_ingest::segment::{Mode, levelling_pose};
use mp_ingest::{Profile, Session};
use nalgebra::Point3;

fn frames_dir() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/real-frames");
    d.join("intrinsics.json").exists().then_some(d)
}

#[test]
fn the_laptop_and_the_box_are_two_instances_apart_from_the_floor() {
    let Some(dir) = frames_dir() else {
        eprintln!("skipped: ../shared/real-frames is not here");
        return;
    };
    let k = Intrinsics::read(&dir.join("intrinsics.json")).unwrap();
    let frames: Vec<_> = (0..3)
        .map(|n| {
            read_frame(
                &dir.join(format!("frame{n}-color.png")),
                &dir.join(format!("frame{n}-depth.png")),
                k.depth_scale,
            )
            .unwrap()
        })
        .collect();
    let local: Vec<Point3<f64>> = points(&frames[0], &k, 4)
        .into_iter()
        .map(|p| Point3::new(p[0], p[1], p[2]))
        .collect();
    let pose = levelling_pose(&local).unwrap();
    // The camera stands about 0.7 m over the floor, looking down.
    assert!(
        (0.4..1.2).contains(&pose.translation.vector.z),
        "{}",
        pose.translation.vector.z
    );
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("real-frames.mcap");
    pack(&frames, &k, &pose, 5.0, None, &out).unwrap();

    let profile = Profile {
        segment: Some(Mode::Geometric),
        ..Profile::default()
    };
    let s = Session::open(&out, &profile).unwrap();
    let mut warnings = Vec::new();
    let (clouds, splits) = observe_split(&s, &profile, &[s.start], 0.004, &mut warnings);
    let split = splits[0].as_ref().unwrap().as_ref().unwrap();
    assert!(split.plane.tilt_deg() < 5.0, "{}", split.plane.tilt_deg());
    let looks: Vec<(u32, Look, nalgebra::Vector3<f64>)> = clouds[0]
        .iter()
        .filter_map(|(id, c)| Look::of(c).map(|l| (*id, l, c.centroid())))
        .collect();
    // The laptop: grey aluminium, 38 cm wide and its screen 21 cm up; the
    // box: white print, 26 cm long, 8 cm high, lying flat. (The cardboard
    // boxes at the back are brown.)
    let find = |wide: std::ops::Range<f64>, high: std::ops::Range<f64>, colour: fn([f64; 3]) -> bool| {
        looks
            .iter()
            .filter(|(_, l, _)| {
                wide.contains(&l.extent[0]) && high.contains(&l.extent[2]) && l.colour.is_some_and(colour)
            })
            .collect::<Vec<_>>()
    };
    let grey = |c: [f64; 3]| c.iter().all(|&x| x > 80.0 && (x - c[0]).abs() < 25.0);
    let light = |c: [f64; 3]| c.iter().sum::<f64>() > 400.0;
    let laptop = find(0.30..0.45, 0.15..0.28, grey);
    let boxes = find(0.20..0.32, 0.05..0.12, light);
    let summary: Vec<String> = looks
        .iter()
        .map(|(id, l, _)| format!("#{id} {:.2}x{:.2}x{:.2}", l.extent[0], l.extent[1], l.extent[2]))
        .collect();
    assert_eq!(laptop.len(), 1, "{summary:?}");
    assert_eq!(boxes.len(), 1, "{summary:?}");
    let (l, b) = (laptop[0], boxes[0]);
    assert_ne!(l.0, b.0);
    assert!((l.2 - b.2).norm() > 0.15, "{summary:?}");
    // The floor is the plane, not a part: nothing wide and flat is left.
    assert!(
        looks
            .iter()
            .all(|(_, l, _)| !(l.extent[0] > 0.5 && l.extent[2] < 0.02)),
        "{summary:?}"
    );
}
