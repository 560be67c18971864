//! The camera frames a viewer shows (`clouds::observe_frames`) are the
//! front end's own: keeping them changes no cloud, and what they say was
//! removed is what the front end dropped on a rig that spills labels.

use mp_datasets::defects::Defects;
use mp_datasets::session::{Options, generate};
use mp_ingest::clouds::{observe, observe_frames};
use mp_ingest::demos::observation_times;
use mp_ingest::{Profile, Session, keyframes};

#[test]
fn the_frames_kept_for_a_viewer_are_the_front_ends_own() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("camera-frames");
    let _ = std::fs::remove_dir_all(&dir);
    let task = mp_datasets::tasks::task("stack-blocks").unwrap();
    let opts = Options {
        width: 160,
        height: 128,
        defects: Defects {
            mask_bleed: 1.5,
            flying_pixels: true,
            ..Defects::default()
        },
        ..Options::default()
    };
    let log = generate(&task, 3, &opts, &dir).unwrap();
    let profile = Profile::default();
    let s = Session::open(&log, &profile).unwrap();
    let (steps, _) = keyframes(&s, &profile).unwrap();
    let times = observation_times(&s, &steps);
    assert_eq!(times.len(), 2, "two steps, two observations");
    let mut w = Vec::new();
    let plain = observe(&s, &profile, &times, 0.004, &mut w);
    let (clouds, frames) = observe_frames(&s, &profile, &times, 0.004, &mut w);
    assert_eq!(plain, clouds, "keeping the frames changed the clouds");
    assert_eq!(frames.len(), times.len());
    for (k, cams) in frames.iter().enumerate() {
        assert_eq!(cams.len(), s.cameras.len(), "observation {k}");
        for c in cams {
            let n = c.width * c.height;
            assert_eq!((c.depth.len(), c.ids.len()), (n, n));
            assert_eq!(c.rgb.as_ref().map(Vec::len), Some(n));
            assert!(
                c.k[0] > 0.0 && c.pose.translation.vector.norm() > 0.1,
                "{}",
                c.camera
            );
        }
        // A bleeding mask puts labels on the table behind the parts: the
        // front end removes some of them, and says where they were.
        let removed: usize = cams.iter().map(|c| c.removed.len()).sum();
        assert!(removed > 0, "observation {k}: nothing removed on a bleeding rig");
        for c in cams {
            for p in &c.removed {
                assert!(p.iter().all(|x| x.is_finite() && x.abs() < 3.0), "{p:?}");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
