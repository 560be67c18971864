//! `mp-infer` as a user meets it: help that teaches, errors that name the
//! file and exit non-zero.

use std::process::Command;

fn mp_infer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mp-infer"))
}

#[test]
fn help_lists_the_options_of_the_issue() {
    let out = mp_infer().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for opt in [
        "--library",
        "--demos",
        "--seeds",
        "--min-fitness",
        "--task",
        "--profile",
        "--out",
        "--csv",
        "--jobs",
        "--holdout",
        "--variant",
        "--rerun",
    ] {
        assert!(text.contains(opt), "{opt} missing from --help");
    }
}

#[test]
fn a_missing_library_is_an_error_naming_it() {
    let dir = std::env::temp_dir().join(format!("mp-infer-cli-{}", std::process::id()));
    let out = mp_infer()
        .args(["--library", dir.join("nowhere").to_str().unwrap(), "x.mcap"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nowhere"), "{err}");
}
