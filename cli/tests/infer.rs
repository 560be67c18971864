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
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-infer-cli");
    let out = mp_infer()
        .args(["--library", dir.join("nowhere").to_str().unwrap(), "x.mcap"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nowhere"), "{err}");
}

/// Two tasks of one library may share a key ("pick up the red block"):
/// `--demos 1` counts per task, so neither task's demos crowd out the
/// other's, and every step is inferred on its own observation. Before,
/// the first task's demos filled the key, the second task lost its first
/// step, and its second step was inferred on the first step's scene (the
/// red block's pick 40 cm off on another simulator's stack).
#[test]
fn demos_are_counted_per_task_and_steps_keep_their_observations() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-infer-shared-key");
    let _ = std::fs::remove_dir_all(&dir);
    let run = |bin: &str, args: &[&str]| {
        let out = Command::new(bin).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{bin} {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let d = |p: &str| dir.join(p).to_str().unwrap().to_owned();
    let ingest = env!("CARGO_BIN_EXE_mp-ingest");
    let task = mp_datasets::tasks::task("stack-blocks").unwrap();
    let opts = mp_datasets::session::Options::default();
    let other = mp_datasets::session::generate(&task, 1, &opts, &dir.join("other")).unwrap();
    let demo = mp_datasets::session::generate(&task, 0, &opts, &dir.join("demos")).unwrap();
    let test = mp_datasets::session::generate(&task, 1000, &opts, &dir.join("test")).unwrap();
    // Another demo under a second task name, ingested first: every key
    // shared, and the other task's demo first in the library.
    run(
        ingest,
        &[
            "--library",
            &d("lib"),
            "--task",
            "a-stack-blocks",
            other.to_str().unwrap(),
        ],
    );
    run(ingest, &["--library", &d("lib"), demo.to_str().unwrap()]);
    let csv = d("pred.csv");
    let out = mp_infer()
        .args([
            "--library",
            &d("lib"),
            "--demos",
            "1",
            "--csv",
            &csv,
            test.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<Vec<String>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_owned).collect())
        .collect();
    let steps: Vec<(&str, &str)> = rows.iter().map(|r| (r[1].as_str(), r[2].as_str())).collect();
    for step in ["1", "2"] {
        for phase in ["pick", "preplace", "place"] {
            assert!(
                steps.contains(&(step, phase)),
                "step {step} {phase} missing: {steps:?}"
            );
        }
    }
    let truth = mp_datasets::truth::Truth::read(&test.with_extension("json")).unwrap();
    for (k, st) in truth.steps.iter().enumerate() {
        let want = &st.keyframes["pick"].tcp_world;
        let row = rows
            .iter()
            .find(|r| r[1] == (k + 1).to_string() && r[2] == "pick")
            .unwrap();
        let m: Vec<f64> = row[3..19].iter().map(|x| x.parse().unwrap()).collect();
        let off =
            ((m[3] - want[0][3]).powi(2) + (m[7] - want[1][3]).powi(2) + (m[11] - want[2][3]).powi(2)).sqrt();
        assert!(
            off < 0.01,
            "step {} pick {:.1} mm from the expert's",
            k + 1,
            off * 1e3
        );
    }
}
