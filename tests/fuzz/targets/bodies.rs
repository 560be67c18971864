//! What each fuzz target runs on one input, shared by the cargo-fuzz
//! targets (`fuzz_targets/`) and the corpus replay in the test suite
//! (`tests/fuzz_corpus.rs`), so that CI replays exactly what was fuzzed.
//!
//! Each body must return, whatever the bytes: an error is fine, a panic,
//! an abort, a hang or a huge allocation is a finding.

use std::path::{Path, PathBuf};

/// A scratch file for readers that take a path, unique per process and
/// thread (libFuzzer's forks and the test harness's threads).
fn scratch(ext: &str, data: &[u8]) -> PathBuf {
    let dir = if Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    };
    let id = format!("{:?}", std::thread::current().id()).replace(|c: char| !c.is_ascii_alphanumeric(), "");
    let path = dir.join(format!("mp-fuzz-{}-{id}.{ext}", std::process::id()));
    if std::fs::write(&path, data).is_err() {
        return PathBuf::from("/nonexistent");
    }
    path
}

/// The readers contain their dependencies' panics on damaged data (the
/// parquet crate's, prost-reflect's) as errors for that input; libFuzzer's
/// hook would abort on those caught panics, so the targets that reach them
/// put the default hook back. A panic that escapes still fails the run.
fn default_panic_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| drop(std::panic::take_hook()));
}

/// The MCAP / CDR / session reader, and on a session that opens, the
/// keyframes and the demonstration (the second pass decodes images).
/// Inputs of odd length are read at positions, as files over the read
/// limit are, so both ways of reading are fuzzed.
pub fn session(data: &[u8]) {
    default_panic_hook();
    let path = scratch("mcap", data);
    let profile = mp_ingest::Profile::default();
    let limit = if data.len() % 2 == 1 {
        0
    } else {
        mp_ingest::mcap_file::READ_LIMIT
    };
    if let Ok(s) = mp_ingest::Session::open_reading(&path, &profile, limit) {
        let _ = mp_ingest::keyframes(&s, &profile);
        let _ = mp_ingest::demos::demonstration(&s, &profile, Some("fuzz"), "fuzz", "0", 0);
    }
    let _ = std::fs::remove_file(&path);
}

/// The PLY reader, as a cloud and as a mesh.
pub fn ply(data: &[u8]) {
    let path = Path::new("fuzz.ply");
    let _ = mp_library::ply::parse_ply(data, path);
    let _ = mp_library::ply::parse_ply_mesh(data, path);
}

/// The Parquet library reader and the predictions reader.
pub fn library(data: &[u8]) {
    default_panic_hook();
    let dir = scratch("d", b"");
    let _ = std::fs::remove_file(&dir);
    let task = dir.join("task=fuzz");
    if std::fs::create_dir_all(&task).is_ok() {
        let file = task.join("0.parquet");
        if std::fs::write(&file, data).is_ok() {
            let _ = mp_library::store::read_file(&file);
            let _ = mp_library::predictions::read(&file);
            let _ = mp_library::store::Library::new(&dir).readable();
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `mp-serve`'s request decoder (msgpack, numpy arrays, the request's
/// fields), which every client's bytes reach before any check of theirs.
pub fn serve_request(data: &[u8]) {
    let _ = mp_cli::serve::parse(data);
}
