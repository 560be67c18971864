//! Files above the read limit (1 GiB) are read at positions instead of
//! whole. Reading a generated session both ways, with the limit lowered to
//! nothing, must give the same session and the same demo samples, for
//! compressed and uncompressed chunks and for a cut-off file read by the
//! linear scan.

use std::path::{Path, PathBuf};

use mp_datasets::session::{Options, generate};
use mp_ingest::mcap_file::{McapFile, READ_LIMIT};
use mp_ingest::{Profile, Session};
use mp_library::DemoSample;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mp-large-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch");
    d
}

fn read(path: &Path, limit: u64) -> (Session, Vec<DemoSample>) {
    let profile = Profile::default();
    let s = Session::open_reading(path, &profile, limit).expect("open");
    let samples = mp_ingest::demos::demonstration(&s, &profile, None, "x", "x", 0)
        .expect("demonstration")
        .samples;
    (s, samples)
}

fn same_both_ways(path: &Path) -> Vec<String> {
    // The summary read from the footer at positions is the mcap crate's.
    let open = |limit| {
        McapFile::open(path, limit)
            .expect("open")
            .summary()
            .expect("summary")
    };
    let (mine, crates) = (open(0), open(READ_LIMIT));
    assert!(!crates.chunk_indexes.is_empty());
    assert_eq!(mine.chunk_indexes, crates.chunk_indexes);
    let topics = |s: &mcap::Summary| {
        let mut t: Vec<_> = s.channels.values().map(|c| (c.id, c.topic.clone())).collect();
        t.sort();
        t
    };
    assert_eq!(topics(&mine), topics(&crates));
    let (whole, a) = read(path, READ_LIMIT);
    let (positioned, b) = read(path, 0);
    assert_eq!(whole.warnings, positioned.warnings, "{}", path.display());
    let counts = |s: &Session| {
        s.channels
            .iter()
            .map(|(t, c)| (t.clone(), c.count))
            .collect::<Vec<_>>()
    };
    assert_eq!(counts(&whole), counts(&positioned));
    assert!(!a.is_empty());
    assert_eq!(
        a,
        b,
        "{}: samples differ between whole and positioned reads",
        path.display()
    );
    whole.warnings
}

#[test]
fn positioned_reads_give_what_whole_reads_give() {
    let dir = scratch("both");
    let task = mp_datasets::tasks::task("phone-on-base").expect("task");
    let small = Options {
        cameras: 1,
        width: 128,
        height: 128,
        ..Options::default()
    };
    let compressed = generate(&task, 3, &small, &dir.join("compressed")).expect("generate");
    let plain = Options {
        uncompressed: true,
        ..small
    };
    let uncompressed = generate(&task, 3, &plain, &dir.join("uncompressed")).expect("generate");
    assert!(same_both_ways(&compressed).is_empty());
    assert!(same_both_ways(&uncompressed).is_empty());

    // Cut off inside the summary: no summary is readable, so both ways
    // scan linearly, up to the data end.
    let bytes = std::fs::read(&compressed).expect("read");
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() - 60]).expect("write");
    let (whole, _) = read(&cut, READ_LIMIT);
    let (positioned, _) = read(&cut, 0);
    assert_eq!(whole.warnings, positioned.warnings);
    assert!(McapFile::open(&cut, 0).expect("open").summary().is_none());
    let _ = std::fs::remove_dir_all(&dir);
}
