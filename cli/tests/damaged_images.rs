//! Sound sessions with one kind of stream damaged throughout (each test
//! damages its own copy with `mp_datasets::recording::rewrite`), run
//! through `mp-ingest` and `mp-infer` as a user runs them: the error or
//! warning must name the topic and the decoder's reason, and the exit
//! status must say what happened.

use std::path::{Path, PathBuf};
use std::process::Command;

use mp_datasets::recording::rewrite;
use mp_datasets::ros;
use mp_datasets::session::{Options, generate};

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("mp-damaged-images-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("dir");
    d
}

/// A phone-on-base session (jpeg colour, png masks, compressedDepth png
/// depth with `compressed`), and a copy of it through `edit`.
fn damaged(
    dir: &Path,
    compressed: bool,
    edit: impl FnMut(&str, ros::Stamp, &[u8]) -> Vec<u8>,
) -> (PathBuf, PathBuf) {
    let task = mp_datasets::tasks::task("phone-on-base").expect("task");
    let opts = Options {
        compressed,
        ..Options::default()
    };
    let sound = generate(&task, 11, &opts, &dir.join("sound")).expect("session");
    let bad = dir.join("damaged.mcap");
    rewrite(&sound, &bad, edit).expect("rewrite");
    (sound, bad)
}

fn run(bin: &str, args: &[&std::ffi::OsStr]) -> (Option<i32>, String) {
    let out = Command::new(bin).args(args).output().expect("run");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code(), text)
}

fn ingest(library: &Path, input: &Path) -> (Option<i32>, String) {
    run(
        env!("CARGO_BIN_EXE_mp-ingest"),
        &["--library".as_ref(), library.as_os_str(), input.as_os_str()],
    )
}

/// Where every depth image fails to decode, the error says that every
/// camera's images failed and why (the topic and the decoder's reason),
/// not that no object was in view.
#[test]
fn ingest_names_why_every_cameras_images_failed() {
    let dir = scratch("depth");
    let (_, bad) = damaged(&dir, true, |topic, stamp, data| {
        if topic.ends_with("/compressedDepth") {
            // A compressedDepth header, then bytes that are no PNG.
            let mut junk = vec![0u8; 12];
            junk.extend_from_slice(b"these bytes are not a png image");
            ros::compressed_image(stamp, "", "16UC1; compressedDepth png", &junk)
        } else {
            data.to_vec()
        }
    });
    let (code, log) = ingest(&dir.join("lib"), &bad);
    assert_eq!(code, Some(2), "{log}");
    assert!(log.contains("every camera's images failed"), "{log}");
    assert!(log.contains("damaged.mcap"), "{log}");
    assert!(
        log.contains("/front/aligned_depth_to_color/image_raw/compressedDepth"),
        "the depth topic is named: {log}"
    );
    assert!(!log.contains("no labelled object in view"), "{log}");
}

/// Colour that does not decode on every frame is left out with one
/// warning per camera and topic, giving the decoder's reason and the
/// count of frame sets affected; the ingest itself succeeds.
#[test]
fn ingest_warns_once_per_camera_when_colour_does_not_decode() {
    let dir = scratch("colour");
    let (_, bad) = damaged(&dir, true, |topic, stamp, data| {
        if topic.ends_with("/color/image_raw/compressed") {
            // A jpeg cut off after its start-of-image marker.
            ros::compressed_image(stamp, "", "jpeg", &[0xff, 0xd8, 0xff, 0xe0, 0x00])
        } else {
            data.to_vec()
        }
    });
    let (code, log) = ingest(&dir.join("lib"), &bad);
    assert_eq!(code, Some(0), "{log}");
    let warnings: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("colour did not decode"))
        .collect();
    assert_eq!(warnings.len(), 3, "one per camera: {log}");
    for cam in ["front", "left", "right"] {
        let w = warnings
            .iter()
            .find(|w| w.contains(&format!("camera '{cam}'")))
            .unwrap_or_else(|| panic!("camera {cam}: {log}"));
        assert!(w.contains(&format!("/{cam}/color/image_raw/compressed")), "{w}");
        // Every frame set that had a colour image lost it.
        let counts: Vec<&str> = w.split(" frame sets").next().unwrap().rsplit(" in ").collect();
        let (n, of) = counts[0].split_once(" of ").expect("n of m");
        assert_eq!(n, of, "{w}");
        assert!(n.parse::<usize>().unwrap() >= 1, "{w}");
    }
}

/// A log in which the policy acts on nothing (the task's objects are not
/// among its labels, so every phase is "not in view") is a failed log:
/// named, counted in the summary, and exit status 2.
#[test]
fn infer_fails_a_log_it_predicted_nothing_for() {
    let dir = scratch("nothing");
    let (sound, bad) = damaged(&dir, false, |topic, stamp, data| {
        if topic == "/labels" {
            ros::label_info(stamp, &[(1, "nothing-we-know")])
        } else {
            data.to_vec()
        }
    });
    let lib = dir.join("lib");
    let (code, log) = ingest(&lib, &sound);
    assert_eq!(code, Some(0), "{log}");
    let (code, log) = run(
        env!("CARGO_BIN_EXE_mp-infer"),
        &[
            "--library".as_ref(),
            lib.as_os_str(),
            "--seeds".as_ref(),
            "1".as_ref(),
            bad.as_os_str(),
        ],
    );
    assert_eq!(code, Some(2), "{log}");
    assert!(log.contains("0 of 1 logs inferred"), "{log}");
    assert!(log.contains("failed logs (1 of 1)"), "{log}");
    assert!(
        log.contains("no action predicted") && log.contains("not in view"),
        "{log}"
    );
}
