//! `mp-serve` on loopback: replayed sessions get exactly `mp-infer`'s
//! predictions, and the server stays up through malformed, oversized,
//! slow, vanishing and too many clients.

mod support;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, RwLock};
use std::time::Duration;

use mp_cli::infer_log;
use mp_cli::serve::msgpack::{self, NdArray, Value};
use mp_cli::serve::{Client, Limits, Served, replay::replay, serve};
use mp_datasets::session::{Options, generate};
use mp_infer::policy::{PolicyConfig, Prediction};
use mp_ingest::Profile;

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("serve-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn record(task: &str, seeds: std::ops::Range<u64>, dir: &Path) -> Vec<PathBuf> {
    let t = mp_datasets::tasks::task(task).unwrap();
    seeds
        .map(|s| generate(&t, s, &Options::default(), dir).unwrap())
        .collect()
}

fn cfg() -> PolicyConfig {
    PolicyConfig {
        seeds: 2,
        ..PolicyConfig::default()
    }
}

/// A server on an ephemeral port with `limits`; its URL.
fn start(library: &Path, limits: Limits) -> (String, Arc<AtomicBool>) {
    let served = Served::load(library, &cfg()).unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    std::thread::spawn(move || serve(listener, Arc::new(RwLock::new(Arc::new(served))), limits, s));
    (format!("ws://{addr}"), stop)
}

fn library(name: &str) -> (PathBuf, Vec<PathBuf>) {
    let dir = scratch(name);
    let demos = record("phone-on-base", 0..2, &dir.join("demos"));
    let tests = record("phone-on-base", 100..102, &dir.join("test"));
    let lib = dir.join("lib");
    let mut batch = mp_ingest::batch::Batch::open(&lib, Default::default(), Duration::from_secs(30)).unwrap();
    for d in &demos {
        batch.ingest(d, &mut |_| {}).unwrap();
    }
    (lib, tests)
}

#[test]
fn a_replayed_session_gets_exactly_mp_infers_predictions_from_clouds_and_from_cameras() {
    let (lib, tests) = library("replay");
    let (url, _) = start(&lib, Limits::default());
    let mut client = Client::connect(&url).unwrap();
    let served = Served::load(&lib, &cfg()).unwrap();
    for log in &tests {
        let voxel = cfg().registration.voxel;
        let rows = replay(log, &Profile::default(), &mut client, voxel, false).unwrap();
        let from_cameras = replay(log, &Profile::default(), &mut client, voxel, true).unwrap();
        assert_eq!(rows.len(), from_cameras.len());
        for (a, b) in rows.iter().zip(&from_cameras) {
            let (a, b) = (a.tcp.expect("a pose"), b.tcp.expect("a pose from the cameras"));
            assert_eq!(
                mp_library::pose::to_row_major(&a),
                mp_library::pose::to_row_major(&b),
                "{}: the camera form gives the clouds' poses, bit for bit",
                log.display()
            );
        }
        let ep = infer_log(log, &Profile::default(), &served.bank, &cfg(), None).unwrap();
        same_poses(&rows, &ep.predictions, &log.display().to_string());
        for (r, p) in rows.iter().zip(&ep.predictions) {
            assert_eq!(r.demo, p.demo);
        }
    }
}

/// The server's rows are `mp-infer`'s predictions, step, phase and pose,
/// bit for bit.
fn same_poses(rows: &[mp_library::predictions::PredictionRecord], preds: &[Prediction], what: &str) {
    assert_eq!(rows.len(), preds.len(), "{what}");
    for (r, p) in rows.iter().zip(preds) {
        assert_eq!((r.step, r.phase), (p.step, p.phase));
        let (a, b) = (r.tcp.expect("a pose from the server"), p.tcp.expect("a pose"));
        assert_eq!(
            mp_library::pose::to_row_major(&a),
            mp_library::pose::to_row_major(&b),
            "{what} step {} {}: bit for bit",
            p.step,
            p.phase
        );
    }
}

/// Raw bytes as a WebSocket binary message; the server's reply, text or
/// decoded.
fn raw(client: &mut Client, bytes: Vec<u8>) -> Result<Value, String> {
    client.send_raw(bytes)
}

#[test]
fn the_server_stays_up_through_bad_clients() {
    let (lib, tests) = library("robust");
    let limits = Limits {
        max_message: 1 << 20,
        max_connections: 8,
        // Long enough that the held connections below still count while
        // the test, on a loaded machine, opens one more.
        idle: Duration::from_secs(5),
        ..Limits::default()
    };
    let (url, _) = start(&lib, limits);
    let addr = url.trim_start_matches("ws://").to_owned();
    let mut c = Client::connect(&url).unwrap();
    // Malformed msgpack, a header larger than the message, a wrong shape,
    // a NaN, a non-map: each a reason, and the connection goes on.
    let e = raw(&mut c, vec![0xc1]).unwrap_err();
    assert!(e.contains("malformed msgpack"), "{e}");
    let e = raw(&mut c, vec![0xdd, 0xff, 0xff, 0xff, 0xff]).unwrap_err();
    assert!(e.contains("declares"), "{e}");
    let pts = |n: usize, w: usize, v: f32| NdArray::from_f32(vec![n, w], &vec![v; n * w]).to_value();
    let req = |o: Value, p: Value| {
        Value::Map(vec![
            (Value::str("task"), Value::str("phone-on-base")),
            (Value::str("object_points"), o),
            (Value::str("placement_points"), p),
        ])
    };
    let e = c.infer(&req(pts(10, 2, 0.0), pts(10, 3, 0.0))).unwrap_err();
    assert!(e.contains("shape [10, 2]"), "{e}");
    let e = c.infer(&req(pts(10, 3, f32::NAN), pts(10, 3, 0.0))).unwrap_err();
    assert!(e.contains("non-finite"), "{e}");
    let e = raw(&mut c, msgpack::to_bytes(&Value::UInt(3))).unwrap_err();
    assert!(e.contains("msgpack map"), "{e}");
    // A request above the limit closes that connection, unread.
    let mut big = Client::connect(&url).unwrap();
    assert!(raw(&mut big, vec![0u8; 2 << 20]).is_err());
    // A client that vanishes mid-request, and one that sends slowly and
    // stops: the idle timeout ends both.
    {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n")
            .unwrap();
    }
    let mut slow = TcpStream::connect(&addr).unwrap();
    slow.write_all(b"GET / HTTP/1.1\r\n").unwrap();
    // More connections than the limit: the extra ones are told 503, so at
    // most the limit's worth go unanswered.
    let held: Vec<TcpStream> = (0..40).filter_map(|_| TcpStream::connect(&addr).ok()).collect();
    let mut told = vec![false; held.len()];
    for _ in 0..10 {
        std::thread::sleep(Duration::from_millis(200));
        for (h, t) in held.iter().zip(told.iter_mut()).filter(|(_, t)| !**t) {
            let mut h = h;
            h.set_read_timeout(Some(Duration::from_millis(10))).unwrap();
            let mut b = [0u8; 12];
            *t = h.read_exact(&mut b).is_ok() && &b == b"HTTP/1.1 503";
        }
        if told.iter().filter(|t| !**t).count() <= 8 {
            break;
        }
    }
    let unanswered = told.iter().filter(|t| !**t).count();
    assert!(
        unanswered <= 8,
        "{unanswered} of 40 connections past a limit of 8 were not told 503"
    );
    drop(held);
    drop(slow);
    // Once the idle ones are gone, a real request is answered.
    std::thread::sleep(Duration::from_secs(6));
    let mut good = Client::connect(&url).unwrap();
    let profile = Profile::default();
    let rows = replay(&tests[0], &profile, &mut good, cfg().registration.voxel, false).unwrap();
    assert!(rows.iter().all(|r| r.tcp.is_some()), "every keyframe predicted");
    // The first connection, idle past the timeout, was closed; a request
    // on it is an error, not a hang.
    assert!(c.infer(&req(pts(10, 2, 0.0), pts(10, 3, 0.0))).is_err());
    // Health on the same port.
    let mut h = TcpStream::connect(&addr).unwrap();
    h.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut text = String::new();
    h.read_to_string(&mut text).unwrap();
    assert!(
        text.starts_with("HTTP/1.1 200") && text.ends_with("ok\n"),
        "{text:?}"
    );
}

/// A library of two mask-free demos of `task` and one mask-free test
/// recording of it.
fn mask_free_library(name: &str, task: &str) -> (PathBuf, PathBuf) {
    let dir = scratch(name);
    let t = mp_datasets::tasks::task(task).unwrap();
    let bare = Options {
        no_masks: true,
        ..Options::default()
    };
    let demos: Vec<PathBuf> = (0..2)
        .map(|s| generate(&t, s, &bare, &dir.join("demos")).unwrap())
        .collect();
    let test = generate(&t, 100, &bare, &dir.join("test")).unwrap();
    let lib = dir.join("lib");
    let mut batch = mp_ingest::batch::Batch::open(&lib, Default::default(), Duration::from_secs(30)).unwrap();
    for d in &demos {
        batch.ingest(d, &mut |_| {}).unwrap();
    }
    (lib, test)
}

/// A recording without masks, in the camera form with the gripper's pose
/// and opening: the server segments the scene from geometry and chooses
/// the parts as `mp-infer` does, to the bit.
#[test]
fn a_mask_free_recording_in_the_camera_form_gets_mp_infers_predictions() {
    let (lib, test) = mask_free_library("mask-free", "phone-on-base");
    let (url, _) = start(&lib, Limits::default());
    let mut client = Client::connect(&url).unwrap();
    let voxel = cfg().registration.voxel;
    assert!(
        replay(&test, &Profile::default(), &mut client, voxel, false).is_err(),
        "a mask-free recording has no labelled clouds to send"
    );
    let rows = replay(&test, &Profile::default(), &mut client, voxel, true).unwrap();
    let served = Served::load(&lib, &cfg()).unwrap();
    let ep = infer_log(&test, &Profile::default(), &served.bank, &cfg(), None).unwrap();
    same_poses(&rows, &ep.predictions, "mask-free");
}

/// A mask-free two-step recording replayed on one connection: the server
/// carries the instances that did not move from step 1 to step 2, so the
/// chosen instances are `mp-infer`'s (whose ids carry across its steps),
/// step by step, as are the poses.
#[test]
fn a_mask_free_episode_keeps_its_instance_ids_across_steps_on_one_connection() {
    let (lib, test) = mask_free_library("mask-free-steps", "stack-blocks");
    let (url, _) = start(&lib, Limits::default());
    let mut client = Client::connect(&url).unwrap();
    let rows = replay(
        &test,
        &Profile::default(),
        &mut client,
        cfg().registration.voxel,
        true,
    )
    .unwrap();
    let served = Served::load(&lib, &cfg()).unwrap();
    let ep = infer_log(&test, &Profile::default(), &served.bank, &cfg(), None).unwrap();
    assert_eq!(rows.len(), ep.predictions.len());
    assert!(ep.predictions.iter().any(|p| p.step == 2 && p.choice.is_some()));
    for (r, p) in rows.iter().zip(&ep.predictions) {
        let c = p.choice.as_ref().expect("a mask-free choice");
        assert_eq!(
            (r.object_instance, r.placement_instance),
            (Some(c.object), Some(c.placement)),
            "step {} {}",
            p.step,
            p.phase
        );
        assert_eq!(
            r.tcp.map(|a| mp_library::pose::to_row_major(&a)),
            p.tcp.map(|b| mp_library::pose::to_row_major(&b))
        );
    }
}

/// Another simulator's stack-two read through its front camera alone
/// (`../shared/policy-dev`; skipped without it): the hand that lingers
/// after the first release hides the blue block at test-0704's second
/// observation. `mp-infer` takes the block from where the first
/// observation saw it; so do the replayed clouds and, within the
/// connection's episode, the server's own fusion of the cameras, pose
/// for pose.
#[test]
fn a_part_the_hand_hides_is_found_alike_by_the_server_and_mp_infer() {
    let dev = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/policy-dev/episodes/stack-two");
    if !dev.join("test-0704.mcap").is_file() {
        eprintln!(
            "skipped: {} is absent (the shared policy sessions)",
            dev.display()
        );
        return;
    }
    let profile = support::front_camera_only();
    let lib = scratch("hidden").join("lib");
    let options = mp_ingest::batch::Options {
        profile: Some(profile.clone()),
        ..Default::default()
    };
    let mut batch = mp_ingest::batch::Batch::open(&lib, options, Duration::from_secs(30)).unwrap();
    batch.ingest(&dev.join("train-0600.mcap"), &mut |_| {}).unwrap();
    drop(batch);
    let (url, _) = start(&lib, Limits::default());
    let mut client = Client::connect(&url).unwrap();
    let served = Served::load(&lib, &cfg()).unwrap();
    let log = dev.join("test-0704.mcap");
    let voxel = cfg().registration.voxel;
    let ep = infer_log(&log, &profile, &served.bank, &cfg(), None).unwrap();
    assert!(
        ep.predictions.iter().all(|p| p.tcp.is_some()),
        "mp-infer: {:?}",
        ep.predictions.iter().map(|p| &p.error).collect::<Vec<_>>()
    );
    for cameras in [false, true] {
        let rows = replay(&log, &profile, &mut client, voxel, cameras).unwrap();
        same_poses(&rows, &ep.predictions, &format!("cameras {cameras}"));
    }
}

/// A label that names two instances (`Options::class_labels`: a
/// distractor labelled as the object), in the camera form: the server
/// tells the object by look as `mp-infer` does, to the bit, in episodes
/// where it is not the lowest id with its label as well.
#[test]
fn a_label_shared_by_two_instances_is_resolved_alike_by_the_server_and_mp_infer() {
    let (lib, _) = library("class-labels");
    let dir = scratch("class-labels-test");
    let t = mp_datasets::tasks::task("phone-on-base").unwrap();
    let opts = Options {
        class_labels: true,
        ..Options::default()
    };
    let (url, _) = start(&lib, Limits::default());
    let served = Served::load(&lib, &cfg()).unwrap();
    let voxel = cfg().registration.voxel;
    let mut not_first = 0;
    for seed in 100..104 {
        let log = generate(&t, seed, &opts, &dir).unwrap();
        let mut client = Client::connect(&url).unwrap();
        let rows = replay(&log, &Profile::default(), &mut client, voxel, true).unwrap();
        let ep = infer_log(&log, &Profile::default(), &served.bank, &cfg(), None).unwrap();
        same_poses(&rows, &ep.predictions, &format!("seed {seed}"));
        let session = mp_ingest::Session::open(&log, &Profile::default()).unwrap();
        let object = t.steps[0].object;
        let first = session
            .labels
            .iter()
            .find(|(_, n)| *n == object)
            .map(|(id, _)| *id);
        let chosen = ep.predictions[0].choice.as_ref().map(|c| c.object);
        assert!(
            chosen.is_some(),
            "seed {seed}: two instances are labelled '{object}'"
        );
        not_first += usize::from(chosen != first);
    }
    assert!(not_first > 0, "every object had the lowest id");
}
