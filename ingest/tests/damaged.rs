//! Recordings damaged in ways a writer or a segmenter gets wrong, each
//! built message by message: the session must read what is sound, say what
//! is not (file, topic, cause), and never hand on a value that is not one.

use std::path::{Path, PathBuf};

use mp_datasets::recording::Recording;
use mp_datasets::ros::{self, Stamp, Transform};
use mp_ingest::{Profile, Session};

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("mp-damaged-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tf(rec: &mut Recording, at: f64, rotation: [f64; 4], translation: [f64; 3]) {
    let stamp = Stamp::from_secs(at);
    let t = Transform {
        parent: "world",
        child: "tcp",
        translation,
        rotation,
    };
    rec.write(
        "/tf",
        "tf2_msgs/msg/TFMessage",
        stamp,
        &ros::tf_message(stamp, &[t]),
    )
    .unwrap();
}

fn record(path: &Path, body: impl FnOnce(&mut Recording)) {
    let mut rec = Recording::create(path, true).unwrap();
    body(&mut rec);
    rec.finish(false).unwrap();
}

#[test]
fn transforms_that_are_not_poses_are_skipped_and_named() {
    let path = scratch("tf").join("nan-tf.mcap");
    record(&path, |rec| {
        tf(rec, 1.0, [0.0, 0.0, 0.0, 1.0], [0.1, 0.0, 0.3]);
        tf(rec, 1.1, [f64::NAN, 0.0, 0.0, 1.0], [0.1, 0.0, 0.3]);
        tf(rec, 1.2, [0.0, 0.0, 0.0, 0.0], [0.1, 0.0, 0.3]);
        tf(rec, 1.3, [0.0, 0.0, 0.0, 1.0], [f64::NAN, 0.0, 0.3]);
        tf(rec, 1.4, [0.0, 0.0, 0.0, 1.0], [0.2, 0.0, 0.3]);
    });
    let s = Session::open(&path, &Profile::default()).unwrap();
    let named: Vec<_> = s
        .warnings
        .iter()
        .filter(|w| w.contains("nan-tf.mcap") && w.contains("/tf") && w.contains("world -> tcp"))
        .collect();
    assert_eq!(named.len(), 3, "{:?}", s.warnings);
    for t in [1.0, 1.1, 1.25, 1.4] {
        let p = s.tf.lookup("world", "tcp", Stamp::from_secs(t).0).unwrap();
        assert!(p.translation.vector.iter().all(|x| x.is_finite()), "NaN at {t} s");
        assert!(p.rotation.coords.iter().all(|x| x.is_finite()), "NaN at {t} s");
    }
}

#[test]
fn one_instance_id_with_two_names_keeps_the_first_and_says_so() {
    let path = scratch("labels").join("labels.mcap");
    record(&path, |rec| {
        for (at, name) in [(1.0, "socket"), (2.0, "charger"), (3.0, "charger")] {
            let stamp = Stamp::from_secs(at);
            let payload = ros::label_info(stamp, &[(7, name), (9, "gripper")]);
            rec.write("/labels", "vision_msgs/msg/LabelInfo", stamp, &payload)
                .unwrap();
        }
    });
    let s = Session::open(&path, &Profile::default()).unwrap();
    assert_eq!(s.labels.get(&7).map(String::as_str), Some("socket"));
    let said: Vec<_> = s
        .warnings
        .iter()
        .filter(|w| w.contains("instance id 7"))
        .collect();
    assert_eq!(said.len(), 1, "{:?}", s.warnings);
    assert!(said[0].contains("labels.mcap") && said[0].contains("/labels") && said[0].contains("'charger'"));
}
