//! The front end on depth as an active stereo camera records it
//! (`mp_datasets::stereo`): thin structures lost in some views, fattened
//! edges, holes and correlated noise. Each check compares the clouds the
//! front end makes with the true surfaces of the same episode (the sidecar's
//! poses, the task's meshes), and with what the same rig makes from ideal
//! depth where that is the fair bar.

use std::path::{Path, PathBuf};

use mp_datasets::defects::Defects;
use mp_datasets::session::{Options, generate};
use mp_datasets::stereo::Stereo;
use mp_datasets::truth::Truth;
use mp_datasets::{Rng, tasks};
use mp_ingest::clouds::{FrontEnd, observe_with};
use mp_ingest::{Profile, Session};
use mp_library::PointCloud;
use nalgebra::Point3;

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("stereo-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn record(task: &str, seed: u64, defects: Defects, dir: &Path) -> PathBuf {
    let t = tasks::task(task).unwrap();
    let opts = Options {
        defects,
        ..Options::default()
    };
    generate(&t, seed, &opts, dir).unwrap()
}

fn stereo() -> Defects {
    Defects {
        stereo: Some(Stereo::default()),
        ..Defects::default()
    }
}

/// The front end's clouds of the first observation, by part name.
fn clouds(log: &Path, front: &FrontEnd) -> Vec<(String, PointCloud)> {
    let profile = Profile::default();
    let s = Session::open(log, &profile).unwrap();
    let truth = Truth::read(&log.with_extension("json")).unwrap();
    let mut w = Vec::new();
    let obs = observe_with(&s, &profile, &[s.start + 100_000_000], 0.004, front, &mut w).remove(0);
    obs.into_iter()
        .filter_map(|(id, c)| Some((truth.labels.get(&(id as u16))?.clone(), c)))
        .collect()
}

/// Dense samples of part `name`'s true surface at the episode's start
/// (world frame), with the part-frame point of each.
fn surface(log: &Path, task: &str, name: &str) -> Vec<(Point3<f64>, Point3<f64>)> {
    let truth = Truth::read(&log.with_extension("json")).unwrap();
    let pose = mp_datasets::truth::pose(&truth.initial_poses_world[name]).unwrap();
    let t = tasks::task(task).unwrap();
    let part = t.parts.iter().find(|p| p.name == name).unwrap();
    let s = part.mesh.sample(20_000, &mut Rng::new(9));
    s.points
        .iter()
        .map(|p| {
            let local = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            (pose * local, local)
        })
        .collect()
}

fn dist2(a: &Point3<f64>, p: &[f32; 3]) -> f64 {
    (a.x - p[0] as f64).powi(2) + (a.y - p[1] as f64).powi(2) + (a.z - p[2] as f64).powi(2)
}

/// Share of the true samples selected by `keep` that have a cloud point
/// within `tol` metres.
fn coverage(
    cloud: &PointCloud,
    surf: &[(Point3<f64>, Point3<f64>)],
    keep: impl Fn(&Point3<f64>) -> bool,
    tol: f64,
) -> f64 {
    let sel: Vec<_> = surf.iter().filter(|(_, l)| keep(l)).collect();
    let hit = sel
        .iter()
        .filter(|(w, _)| cloud.points.iter().any(|p| dist2(w, p) <= tol * tol))
        .count();
    hit as f64 / sel.len().max(1) as f64
}

/// Share of the cloud's points farther than `tol` from every true sample.
fn stray(cloud: &PointCloud, surf: &[(Point3<f64>, Point3<f64>)], tol: f64) -> f64 {
    let far = cloud
        .points
        .iter()
        .filter(|p| surf.iter().all(|(w, _)| dist2(w, p) > tol * tol))
        .count();
    far as f64 / cloud.len().max(1) as f64
}

fn cloud_of<'a>(c: &'a [(String, PointCloud)], name: &str) -> &'a PointCloud {
    &c.iter().find(|(n, _)| n == name).unwrap().1
}

/// The front end as it was before stereo depth: no temporal fusion, no
/// edge band.
fn single_frame() -> FrontEnd {
    FrontEnd {
        temporal: false,
        edges: false,
        ..FrontEnd::default()
    }
}

/// A real stereo rig (2 mm / 0.3° of calibration error, a segmenter that
/// bleeds 1.5 px): at a part's silhouette the mask and the depth both
/// spread outward, so the band carries the part's label at the part's
/// depth, a few millimetres outside it, and it moves the cameras'
/// alignment too. Peeling the band (`trim`) is off by default, since a
/// foreign rig's thin handle is all band (docs/registration.md); asked
/// for, it keeps the fattened points out. The spread alone is what the
/// trim is for: the window's blend (`edge_blend`, points in the gap) is
/// left out here, as is the harder noise that came with it.
#[test]
fn with_the_trim_fattened_edge_points_do_not_reach_the_parts_clouds() {
    let dir = scratch("edges");
    let rig = Defects {
        calib_error: Some((0.002, 0.3)),
        mask_bleed: 1.5,
        stereo: Some(Stereo {
            edge_blend: 0.0,
            sigma_px: 0.08,
            ..Stereo::default()
        }),
        ..Defects::default()
    };
    let (mut before, mut after) = (Vec::new(), Vec::new());
    for seed in 0..2 {
        let log = record("mug-on-coaster", seed, rig.clone(), &dir);
        let old = clouds(&log, &single_frame());
        let new = clouds(
            &log,
            &FrontEnd {
                trim: true,
                ..FrontEnd::default()
            },
        );
        for part in ["mug", "coaster"] {
            let surf = surface(&log, "mug-on-coaster", part);
            before.push(stray(cloud_of(&old, part), &surf, 0.008));
            after.push(stray(cloud_of(&new, part), &surf, 0.008));
        }
    }
    let pct = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{:.1} %", 100.0 * x))
            .collect::<Vec<_>>()
    };
    eprintln!(
        "points over 8 mm off their part: {:?} single frame, {:?} now",
        pct(&before),
        pct(&after)
    );
    assert!(
        before.iter().sum::<f64>() / before.len() as f64 > 0.05,
        "the defect is there: {:?}",
        pct(&before)
    );
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        after.iter().all(|&a| a < 0.04),
        "edge points kept: {:?} now",
        pct(&after)
    );
    assert!(
        mean(&after) < 0.4 * mean(&before),
        "edge points: {:?} single frame, {:?} now",
        pct(&before),
        pct(&after)
    );
}

/// Stereo noise is smooth over the matching window, so a voxel grid cannot
/// average it away; the frames of the still scene can.
#[test]
fn a_flat_face_under_stereo_noise_is_refined_by_the_still_frames() {
    let dir = scratch("face");
    // The coaster's top face, 12 by 12 cm at z = 8 mm in its frame.
    let face_error = |log: &Path, front: &FrontEnd| {
        let truth = Truth::read(&log.with_extension("json")).unwrap();
        let pose = mp_datasets::truth::pose(&truth.initial_poses_world["coaster"]).unwrap();
        let c = clouds(log, front);
        let e: Vec<f64> = cloud_of(&c, "coaster")
            .points
            .iter()
            .filter_map(|p| {
                let l = pose.inverse() * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let on = l.x.abs() < 0.045 && l.y.abs() < 0.045 && (l.z - 0.008).abs() < 0.01;
                on.then_some(l.z - 0.008)
            })
            .collect();
        assert!(e.len() > 300, "the face is seen: {} points", e.len());
        (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()
    };
    for seed in 0..2 {
        let clean = record("mug-on-coaster", seed, Defects::default(), &dir.join("clean"));
        let st = record("mug-on-coaster", seed, stereo(), &dir.join("stereo"));
        let ideal = face_error(&clean, &FrontEnd::default());
        let one = face_error(&st, &single_frame());
        let fused = face_error(&st, &FrontEnd::default());
        eprintln!(
            "seed {seed}: face rms {:.2} mm clean, stereo {:.2} mm from one frame, {:.2} mm fused",
            ideal * 1e3,
            one * 1e3,
            fused * 1e3
        );
        // The margin: five or six frames at 5 Hz, of noise that is smooth
        // over the matching window, take stereo's 2.5 mm per pixel at 0.9 m
        // down by a quarter; the bar is the clean cloud's error plus 2.5 mm.
        assert!(fused < ideal + 0.0025, "fused {:.2} mm", fused * 1e3);
        assert!(
            fused < 0.85 * one,
            "fused {:.2} mm against {:.2} mm",
            fused * 1e3,
            one * 1e3
        );
    }
}

/// The handle's outer bar, seen by one camera and not by another (the
/// other sees the body in front of it, or the bar edge on): the cloud keeps
/// what the one camera saw, and the edge band does not eat the bar.
#[test]
fn a_handle_lost_to_one_camera_is_kept_from_another() {
    let dir = scratch("handle");
    let bar = |l: &Point3<f64>| l.x > 0.062;
    let profile = Profile::default();
    for seed in 0..2 {
        let log = record("mug-on-coaster", seed, stereo(), &dir);
        let surf = surface(&log, "mug-on-coaster", "mug");
        let truth = Truth::read(&log.with_extension("json")).unwrap();
        let mug = *truth.labels.iter().find(|(_, n)| *n == "mug").unwrap().0 as u32;
        let s = Session::open(&log, &profile).unwrap();
        let mut w = Vec::new();
        let views = mp_ingest::clouds::views(&s, &profile, &[s.start + 100_000_000], &mut w).remove(0);
        let per_camera: Vec<f64> = views
            .iter()
            .map(|v| {
                let points = (0..v.depth.len())
                    .filter(|&i| v.ids[i] == mug)
                    .filter_map(|i| v.point(i))
                    .map(|p| [p.x as f32, p.y as f32, p.z as f32])
                    .collect();
                let c = PointCloud {
                    points,
                    colors: None,
                    normals: None,
                };
                coverage(&c, &surf, bar, 0.004)
            })
            .collect();
        let best = per_camera.iter().copied().fold(0.0, f64::max);
        let worst = per_camera.iter().copied().fold(1.0, f64::min);
        assert!(
            best > 0.3 && worst < 0.1,
            "one camera sees the bar, one does not: {per_camera:?}"
        );
        let c = clouds(&log, &FrontEnd::default());
        let kept = coverage(cloud_of(&c, "mug"), &surf, bar, 0.005);
        eprintln!("seed {seed}: bar seen by the cameras {per_camera:.2?}, {kept:.2} of it in the cloud");
        assert!(
            kept >= 0.9 * best,
            "the cloud keeps {kept:.2} of the bar, one camera saw {best:.2}"
        );
    }
}

/// The first frame of `topic`'s depth as recorded (metres, 0 = none).
fn first_depth(log: &Path, topic: &str) -> mp_ingest::images::Raster<f32> {
    let bytes = std::fs::read(log).unwrap();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == topic {
            let schema = m.channel.schema.as_ref().unwrap().name.clone();
            let msg = mp_ingest::images::parse(&schema, &m.channel.message_encoding, &[], &m.data).unwrap();
            return mp_ingest::images::depth(&msg, 1.0).unwrap();
        }
    }
    panic!("no {topic} in {}", log.display())
}

/// Median of |z(u-1) - 2 z(u) + z(u+1)| along rows where all three read,
/// millimetres: about nothing on smooth surfaces rendered ideally, the
/// matcher's noise on a stereo camera's.
fn roughness_mm(d: &mp_ingest::images::Raster<f32>) -> f64 {
    let mut r: Vec<f64> = Vec::new();
    for v in 0..d.height {
        let row = &d.pixels[v * d.width..(v + 1) * d.width];
        for u in 1..d.width - 1 {
            let (a, b, c) = (row[u - 1], row[u], row[u + 1]);
            if a > 0.0 && b > 0.0 && c > 0.0 {
                r.push(((a - 2.0 * b + c).abs() * 1000.0) as f64);
            }
        }
    }
    r.sort_by(f64::total_cmp);
    r[r.len() / 2]
}

/// realsense-ros without `align_depth` on a stereo camera: the depth the
/// recording holds on `depth/image_rect_raw` is that camera's own
/// matcher's, at its own resolution. Before, the stereo model was run on
/// the colour camera's depth and thrown away, and the depth camera's
/// render went out without any noise (median roughness 0).
#[test]
fn a_depth_camera_of_its_own_records_stereo_depth() {
    let dir = scratch("unaligned");
    let t = tasks::task("phone-on-base").unwrap();
    let record = |matcher: bool, name: &str| {
        let opts = Options {
            unaligned_depth: true,
            noise: false,
            defects: if matcher { stereo() } else { Defects::default() },
            ..Options::default()
        };
        generate(&t, 3, &opts, &dir.join(name)).unwrap()
    };
    let (ideal, stereo) = (record(false, "ideal"), record(true, "stereo"));
    let (a, b) = (
        first_depth(&ideal, "/front/depth/image_rect_raw"),
        first_depth(&stereo, "/front/depth/image_rect_raw"),
    );
    // The depth camera's size, not the colour camera's 320x240.
    assert_eq!((b.width, b.height), (a.width, a.height));
    assert!(b.width < 320, "{}x{}", b.width, b.height);
    let (ra, rb) = (roughness_mm(&a), roughness_mm(&b));
    assert!(ra < 0.5 && rb > 2.0, "ideal {ra:.2} mm, stereo {rb:.2} mm");
}
