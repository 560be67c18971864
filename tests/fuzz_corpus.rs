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

/// The fuzzers' Parquet finds are each refused as that file's damage,
/// and the well-formed files beside them (ours and pyarrow's) still read:
/// the size checks reject lies, not layouts.
#[test]
fn damaged_parquet_files_are_named_and_good_ones_read() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz/corpus/library");
    let read = |name: &str| mp_library::store::read_file(&dir.join(name));
    // A footer list claiming 1.7 billion elements (once a 175 GB
    // allocation that aborted the process).
    let err = read("crash-footer-list-alloc.parquet").unwrap_err().to_string();
    assert!(
        err.contains("damaged footer") && err.contains("elements"),
        "{err}"
    );
    // A footer of booleans the parquet crate took 3 s to skip.
    let err = read("slow-unit-704dac0dc3b641691d51e837bc9e901ab2ee69ec")
        .unwrap_err()
        .to_string();
    assert!(err.contains("damaged footer"), "{err}");
    // A page header listing 247 million fields past the end of the file
    // (once minutes of empty reads).
    let err = read("timeout-313c155554b9fa0f36515b9bafe18674750a9400")
        .unwrap_err()
        .to_string();
    assert!(err.contains("damaged page header"), "{err}");
    for good in ["samples.parquet", "samples-pyarrow.parquet"] {
        let samples = read(good).unwrap_or_else(|e| panic!("{good}: {e}"));
        assert!(!samples.is_empty(), "{good}");
    }
    for good in ["predictions.parquet", "predictions-pyarrow.parquet"] {
        let rows = mp_library::predictions::read(&dir.join(good)).unwrap_or_else(|e| panic!("{good}: {e}"));
        assert!(!rows.is_empty(), "{good}");
    }
}

#[test]
fn the_serve_request_corpus_replays() {
    assert!(
        replay("serve_request", bodies::serve_request) > 0,
        "an empty corpus tests nothing"
    );
}
