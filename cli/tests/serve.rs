//! `mp-serve` as a process: SIGHUP (or, with `--watch`, a change to its
//! files) reloads a changed library, a damaged one is refused while the
//! old one keeps serving, and SIGTERM answers the requests in flight
//! before the process exits 0.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use mp_cli::serve::Client;
use mp_cli::serve::msgpack::Value;
use mp_cli::serve::replay::step_requests;
use mp_datasets::session::{Options, generate};
use mp_ingest::Profile;

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("mp-serve-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn ingest(lib: &Path, session: &Path) {
    let mut b = mp_ingest::batch::Batch::open(lib, Default::default(), Duration::from_secs(30)).unwrap();
    b.ingest(session, &mut |_| {}).unwrap();
}

/// The server's stderr lines, as they come.
fn lines(err: ChildStderr) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for l in BufReader::new(err).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    rx
}

fn wait_for(rx: &mpsc::Receiver<String>, what: &str) -> String {
    loop {
        match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(l) if l.contains(what) => return l,
            Ok(_) => continue,
            Err(e) => panic!("no line with '{what}' from mp-serve: {e}"),
        }
    }
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig}");
}

/// `mp-serve` on `lib` at a free port, one seed, with `extra` arguments:
/// the process, its stderr lines, and the URL it says it serves on.
fn start(lib: &Path, extra: &[&str]) -> (Child, mpsc::Receiver<String>, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_mp-serve"))
        .args([
            "--library",
            lib.to_str().unwrap(),
            "--bind",
            "127.0.0.1:0",
            "--seeds",
            "1",
        ])
        .args(extra)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = lines(child.stderr.take().unwrap());
    let started = wait_for(&rx, " on ws://");
    let url = started[started.find("ws://").unwrap()..].trim().to_owned();
    (child, rx, url)
}

fn demos_per_key(url: &str) -> Vec<u64> {
    let c = Client::connect(url).unwrap();
    match c.metadata.get("demos_per_key") {
        Some(Value::Map(m)) => m.iter().filter_map(|(_, v)| v.as_u64()).collect(),
        _ => panic!("no demos_per_key in the metadata"),
    }
}

#[test]
fn sighup_reloads_a_damaged_library_is_refused_and_sigterm_drains() {
    let dir = scratch("signals");
    let task = mp_datasets::tasks::task("phone-on-base").unwrap();
    let demos: Vec<PathBuf> = (0..2)
        .map(|s| generate(&task, s, &Options::default(), &dir.join("demos")).unwrap())
        .collect();
    let test = generate(&task, 100, &Options::default(), &dir.join("test")).unwrap();
    let lib = dir.join("lib");
    ingest(&lib, &demos[0]);
    let (mut child, rx, url) = start(&lib, &[]);
    assert_eq!(demos_per_key(&url), vec![1, 1, 1]);

    // A second demo, then SIGHUP: the new library is served.
    ingest(&lib, &demos[1]);
    signal(&child, "-HUP");
    wait_for(&rx, "reloaded");
    assert_eq!(demos_per_key(&url), vec![2, 2, 2]);

    // A damaged file: refused, and the library before it keeps serving.
    let bad = lib.join("task=phone-on-base").join("0000000000000000.parquet");
    std::fs::write(&bad, b"PAR1 not a parquet file").unwrap();
    signal(&child, "-HUP");
    wait_for(&rx, "not reloaded");
    assert_eq!(demos_per_key(&url), vec![2, 2, 2]);
    std::fs::remove_file(&bad).unwrap();

    // Four clients' requests queued, then SIGTERM: every one is answered
    // and the process exits 0.
    let metadata = Client::connect(&url).unwrap().metadata;
    let reqs = step_requests(&test, &Profile::default(), &metadata, 0.004, false).unwrap();
    let req = reqs.steps[0].3.clone().unwrap();
    let clients: Vec<_> = (0..4)
        .map(|_| {
            let (url, req) = (url.clone(), req.clone());
            std::thread::spawn(move || Client::connect(&url).and_then(|mut c| c.infer(&req)))
        })
        .collect();
    std::thread::sleep(Duration::from_millis(150));
    signal(&child, "-TERM");
    for c in clients {
        let reply = c.join().unwrap().expect("answered before the server exits");
        assert_eq!(reply.get("refusal"), Some(&Value::Nil));
    }
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    wait_for(&rx, "stopped");
}

#[test]
fn watch_reloads_a_changed_library_without_a_signal() {
    let dir = scratch("watch");
    let task = mp_datasets::tasks::task("phone-on-base").unwrap();
    let demos: Vec<PathBuf> = (0..2)
        .map(|s| generate(&task, s, &Options::default(), &dir.join("demos")).unwrap())
        .collect();
    let lib = dir.join("lib");
    ingest(&lib, &demos[0]);
    let (mut child, rx, url) = start(&lib, &["--watch"]);
    assert_eq!(demos_per_key(&url), vec![1, 1, 1]);

    // A demo added: seen and served, with no signal sent.
    ingest(&lib, &demos[1]);
    wait_for(&rx, "mp-serve: reloaded");
    assert_eq!(demos_per_key(&url), vec![2, 2, 2]);

    // A damaged file: refused once, the library before it served on; once
    // it is gone, the library is loaded again.
    let bad = lib.join("task=phone-on-base").join("0000000000000000.parquet");
    std::fs::write(&bad, b"PAR1 not a parquet file").unwrap();
    wait_for(&rx, "not reloaded");
    assert_eq!(demos_per_key(&url), vec![2, 2, 2]);
    std::fs::remove_file(&bad).unwrap();
    wait_for(&rx, "mp-serve: reloaded");
    assert_eq!(demos_per_key(&url), vec![2, 2, 2]);

    signal(&child, "-TERM");
    assert!(child.wait().unwrap().success());
}

/// A bounded soak: four clients, every third request a fault (malformed
/// msgpack, a wrong shape, a NaN, a message over the limit, a client that
/// hangs up mid-request). Every fault gets its error reply, every valid
/// request its action, and the server is up after it with its resident
/// memory within a bound.
#[test]
fn a_soak_with_faults_answers_everything_and_the_server_stays_up() {
    let dir = scratch("soak");
    let task = mp_datasets::tasks::task("phone-on-base").unwrap();
    let demo = generate(&task, 0, &Options::default(), &dir.join("demos")).unwrap();
    let test = generate(&task, 100, &Options::default(), &dir.join("test")).unwrap();
    let lib = dir.join("lib");
    ingest(&lib, &demo);
    let (mut child, _rx, url) = start(&lib, &["--max-request-mib", "16"]);
    let metadata = Client::connect(&url).unwrap().metadata;
    let reqs = step_requests(&test, &Profile::default(), &metadata, 0.004, false).unwrap();
    let pool: Vec<Value> = reqs.steps.iter().filter_map(|s| s.3.clone().ok()).collect();
    assert!(!pool.is_empty());

    let requests = 45;
    let run = mp_cli::serve::load::run(&url, &pool, 4, requests, Some(3)).unwrap();
    let sent: usize = run.faults.iter().map(|f| f.1).sum();
    assert_eq!(sent, requests / 3);
    for (kind, n, answered) in &run.faults {
        assert!(*n > 0, "no {kind} fault sent");
        assert_eq!(n, answered, "{kind}: {answered} of {n} got the error reply");
    }
    assert_eq!(run.failed, 0);
    assert_eq!(run.served + run.refused, requests - sent);
    assert_eq!(run.refused, 0, "a valid request was refused");

    // Still up and answering, within its memory.
    assert!(child.try_wait().unwrap().is_none(), "the server exited");
    assert_eq!(demos_per_key(&url), vec![1, 1, 1]);
    let rss_mib = mp_cli::serve::load::peak_rss_kb(child.id()).unwrap() / 1024;
    assert!(rss_mib < 256, "peak resident memory {rss_mib} MiB");
    signal(&child, "-TERM");
    assert!(child.wait().unwrap().success());
}
