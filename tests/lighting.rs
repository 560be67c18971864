//! `mp-datasets generate --lighting`: each camera records the scene under
//! its own exposure and white balance, and nothing else in the session
//! moves (the same depth, masks and poses as without it), so a policy's
//! loss under it is the colours' alone; and the front end brings the
//! cameras back to one exposure.

use mp_datasets::defects::Defects;
use mp_datasets::session::{Options, generate};
use mp_ingest::clouds::{FrontEnd, observe_frames_with};
use mp_ingest::demos::observation_times;
use mp_ingest::{Profile, Session, keyframes};

fn frames(lighting: f64, front: &FrontEnd, dir: &std::path::Path) -> Vec<mp_ingest::clouds::CameraFrame> {
    let _ = std::fs::remove_dir_all(dir);
    let task = mp_datasets::tasks::task("mug-on-coaster").unwrap();
    let opts = Options {
        width: 160,
        height: 128,
        defects: Defects {
            lighting,
            ..Defects::default()
        },
        ..Options::default()
    };
    let log = generate(&task, 4, &opts, dir).unwrap();
    let profile = Profile::default();
    let s = Session::open(&log, &profile).unwrap();
    let (steps, _) = keyframes(&s, &profile).unwrap();
    let times = observation_times(&s, &steps);
    let (_, mut frames) = observe_frames_with(&s, &profile, &times[..1], 0.004, front, &mut Vec::new());
    let _ = std::fs::remove_dir_all(dir);
    frames.remove(0)
}

/// Each camera's gain per channel of `lit` over `plain`, checking that
/// nothing but the colours moved and that each channel is one gain.
fn gains(plain: &[mp_ingest::clouds::CameraFrame], lit: &[mp_ingest::clouds::CameraFrame]) -> Vec<[f64; 3]> {
    assert_eq!(plain.len(), 3);
    let mut per_camera = Vec::new();
    for (p, l) in plain.iter().zip(lit) {
        assert_eq!(p.camera, l.camera);
        assert_eq!(p.depth, l.depth, "{}: depth moved", p.camera);
        assert_eq!(p.ids, l.ids, "{}: ids moved", p.camera);
        assert_eq!(p.pose, l.pose, "{}: pose moved", p.camera);
        let (pc, lc) = (p.rgb.as_ref().unwrap(), l.rgb.as_ref().unwrap());
        // Each channel's gain, from the pixels neither dark nor clipped.
        let gain = [0, 1, 2].map(|k| {
            let mut r: Vec<f64> = pc
                .iter()
                .zip(lc)
                .filter(|(a, b)| a[k] >= 40 && b[k] < 250)
                .map(|(a, b)| b[k] as f64 / a[k] as f64)
                .collect();
            r.sort_by(f64::total_cmp);
            let g = r[r.len() / 2];
            // One gain for the whole image: every pixel within rounding.
            let off = r.iter().filter(|x| (*x - g).abs() > 0.02).count();
            assert!(
                off * 100 <= r.len(),
                "{}: channel {k} is not one gain ({off} of {})",
                p.camera,
                r.len()
            );
            g
        });
        assert!(
            gain.iter().all(|g| (0.6..=1.6).contains(g)),
            "{}: {gain:?}",
            p.camera
        );
        per_camera.push(gain);
    }
    per_camera
}

/// The largest spread of one channel's gain across the cameras.
fn spread(per_camera: &[[f64; 3]]) -> f64 {
    (0..3)
        .map(|k| {
            let v: Vec<f64> = per_camera.iter().map(|g| g[k]).collect();
            v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
        })
        .fold(0.0, f64::max)
}

#[test]
fn a_lit_session_differs_in_colour_alone_and_its_cameras_are_brought_to_one_exposure() {
    let root = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"));
    // As recorded: the cameras settle apart.
    let raw = FrontEnd {
        exposure: false,
        ..FrontEnd::default()
    };
    let recorded = gains(
        &frames(0.0, &raw, &root.join("lighting-plain-raw")),
        &frames(0.3, &raw, &root.join("lighting-lit-raw")),
    );
    assert!(spread(&recorded) > 0.05, "{recorded:?}");
    // Through the front end (ingest's `exposure`), each channel's gain is
    // one for the rig.
    let front = FrontEnd::default();
    let balanced = gains(
        &frames(0.0, &front, &root.join("lighting-plain")),
        &frames(0.3, &front, &root.join("lighting-lit")),
    );
    assert!(spread(&balanced) < 0.015, "{balanced:?}");
    // Only their disagreement is taken out: the scene's own exposure,
    // common to the cameras, stays.
    assert!(balanced[0].iter().any(|g| (g - 1.0).abs() > 0.05), "{balanced:?}");
}

/// A scene lit anew since its demo (`--scene-exposure`: one gain for all
/// its cameras), recorded without masks: the identity reads each part's
/// colour through the pair's one exposure, so the charger is told from a
/// teal toy of its size that comes out nearer in RGB (test seed 103), and
/// its socket from a look-alike (seed 105). With the colours as recorded
/// alone (main before it), this fails.
#[test]
fn a_scene_lit_anew_since_its_demo_is_told_apart_by_its_parts_together() {
    let root = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("lighting-scene");
    let _ = std::fs::remove_dir_all(&root);
    let task = mp_datasets::tasks::task("plug-charger").unwrap();
    let opts = Options {
        no_masks: true,
        defects: Defects {
            scene_exposure: 0.6,
            ..Defects::default()
        },
        ..Options::default()
    };
    let profile = Profile::default();
    let demo = generate(&task, 0, &opts, &root.join("demo")).unwrap();
    let s = Session::open(&demo, &profile).unwrap();
    let name = demo.display().to_string();
    let samples = mp_ingest::demos::demonstration(&s, &profile, None, &name, &name, 0)
        .unwrap()
        .samples;
    let cfg = mp_infer::policy::PolicyConfig::default();
    let bank = mp_infer::policy::DemoBank::new(samples, &cfg);
    for seed in [103, 105] {
        let test = generate(&task, seed, &opts, &root.join("test")).unwrap();
        let ep = mp_cli::infer_log(&test, &profile, &bank, &cfg, None).unwrap();
        assert_eq!(ep.predictions.len(), 3, "seed {seed}");
        for p in &ep.predictions {
            let (Some(tcp), Some(expert)) = (p.tcp, p.expert) else {
                panic!("seed {seed} {:?}: {:?}", p.phase, p.error)
            };
            // The charger turns a half turn into its socket alike, so the
            // position is the test: a distractor is centimetres away.
            let off = (tcp.translation.vector - expert.translation.vector).norm();
            assert!(off < 0.01, "seed {seed} {:?}: {:.1} mm", p.phase, off * 1e3);
        }
    }
    let _ = std::fs::remove_dir_all(&root);
}
