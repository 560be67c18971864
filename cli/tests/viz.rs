//! `mp-viz` on bad input: an error naming the library, exit 1, no file.

use std::process::Command;

#[test]
fn an_empty_library_is_an_error_and_writes_nothing() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-viz-cli");
    std::fs::create_dir_all(&dir).unwrap();
    let rrd = dir.join("lib.rrd");
    let out = Command::new(env!("CARGO_BIN_EXE_mp-viz"))
        .args(["library", dir.to_str().unwrap(), "--out", rrd.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(dir.to_str().unwrap()) && err.contains("no demo samples"),
        "{err}"
    );
    assert!(!rrd.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}
