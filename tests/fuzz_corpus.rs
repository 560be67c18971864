//! Replays the fuzzing corpus (`tests/fuzz/corpus/<target>/`: the seeds
//! the fuzzers kept, minimised, and every input that once crashed one)
//! through the same bodies the cargo-fuzz targets run. A regression is a
//! panic here, or an abort or a hang that fails the test binary.

#[path = "fuzz/targets/bodies.rs"]
mod bodies;

use std::path::Path;

fn replay(target: &str, body: fn(&[u8])) -> usize {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fuzz/corpus")
        .join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    for f in &files {
        let data = std::fs::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        body(&data);
    }
    files.len()
}

#[test]
fn the_session_corpus_replays() {
    assert!(
        replay("session", bodies::session) > 0,
        "an empty corpus tests nothing"
    );
}

#[test]
fn the_ply_corpus_replays() {
    assert!(replay("ply", bodies::ply) > 0, "an empty corpus tests nothing");
}

#[test]
fn the_library_corpus_replays() {
    assert!(
        replay("library", bodies::library) > 0,
        "an empty corpus tests nothing"
    );
}
