//! `mp-ingest` as a user runs it, output piped (as in CI or a script).

use std::path::Path;
use std::process::Command;

use mp_datasets::session::{Options, generate};

fn ingest(library: &Path, profile: &Path, session: &Path) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_mp-ingest"))
        .arg("--library")
        .arg(library)
        .arg("--profile")
        .arg(profile)
        .arg(session)
        .output()
        .expect("run mp-ingest");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The gripper cloud of the library's pick sample (step 1).
fn pick_gripper_points(library: &Path) -> usize {
    let lib = mp_library::store::Library::new(library);
    let files = lib.files().expect("library files");
    let samples: Vec<_> = files
        .iter()
        .flat_map(|f| mp_library::store::read_file(f).expect("samples"))
        .collect();
    let pick = samples
        .iter()
        .find(|s| s.phase == mp_library::Phase::Pick)
        .expect("a pick sample");
    pick.part_a.len()
}

#[test]
fn the_profiles_gripper_mesh_is_used_and_a_bad_one_is_reported() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-ingest-cli");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let opts = Options {
        cameras: 2,
        width: 320,
        height: 240,
        ..Options::default()
    };
    let task = mp_datasets::tasks::task("phone-on-base").expect("task");
    let session = generate(&task, 3, &opts, &dir).expect("session");

    // A 2 × 10 cm plate as one OBJ quad, beside the profile that names it.
    std::fs::write(
        dir.join("plate.obj"),
        "o plate\nv -0.01 -0.05 -0.1\nv 0.01 -0.05 -0.1\nv 0.01 0.05 -0.1\nv -0.01 0.05 -0.1\nf 1 2 3 4\n",
    )
    .expect("obj");
    std::fs::write(dir.join("mesh.toml"), "gripper_mesh = \"plate.obj\"\n").expect("profile");
    std::fs::write(dir.join("none.toml"), "").expect("profile");
    std::fs::write(dir.join("bad.toml"), "gripper_mesh = \"gone.stl\"\n").expect("profile");

    let (ok, log) = ingest(&dir.join("lib-mesh"), &dir.join("mesh.toml"), &session);
    assert!(ok, "{log}");
    let (ok, log_builtin) = ingest(&dir.join("lib-builtin"), &dir.join("none.toml"), &session);
    assert!(ok, "{log_builtin}");
    // The plate sampled on its surface, one point per 2 mm voxel: about
    // 10 × 50 of them.
    let plate = pick_gripper_points(&dir.join("lib-mesh"));
    assert!((500..1300).contains(&plate), "{plate} points from the plate mesh");
    assert_ne!(plate, pick_gripper_points(&dir.join("lib-builtin")));

    // A missing mesh: ingest goes on with the built-in gripper and says so
    // on a piped stderr, naming the file.
    let (ok, log) = ingest(&dir.join("lib-bad"), &dir.join("bad.toml"), &session);
    assert!(ok, "{log}");
    assert!(
        log.contains("warning: gripper_mesh") && log.contains("gone.stl"),
        "{log}"
    );
    assert!(
        log.contains("wrote 3 samples"),
        "per-file lines must reach a pipe: {log}"
    );
    assert_eq!(
        pick_gripper_points(&dir.join("lib-bad")),
        pick_gripper_points(&dir.join("lib-builtin"))
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A fresh directory holding one generated phone-on-base session.
fn dir_with_session(name: &str, seed: u64) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("mp-ingest-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let task = mp_datasets::tasks::task("phone-on-base").expect("task");
    let session = generate(&task, seed, &Options::default(), &dir).expect("session");
    (dir, session)
}

/// `mp-ingest --library LIB INPUTS...`: exit code and stderr.
fn ingest_batch(library: &Path, inputs: &[&Path]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_mp-ingest"))
        .arg("--library")
        .arg(library)
        .args(inputs)
        .output()
        .expect("run mp-ingest");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_damaged_input_fails_the_run_but_not_the_batch() {
    let (dir, good) = dir_with_session("batch", 4);
    let bad = dir.join("broken.mcap");
    std::fs::write(&bad, b"\x89MCAP0\r\nnot a recording").expect("bad file");
    let (code, log) = ingest_batch(&dir.join("lib"), &[&bad, &good]);
    // 2: some inputs failed (1 is for a run that could not start).
    assert_eq!(code, Some(2), "{log}");
    assert!(
        log.contains("failed inputs (1 of 2)"),
        "a per-input summary: {log}"
    );
    assert!(log.contains("broken.mcap"), "the error names the file: {log}");
    let listed = log.split("failed inputs (1 of 2):").nth(1).unwrap_or_default();
    assert_eq!(
        listed.matches("broken.mcap").count(),
        1,
        "the failure list names the file once: {listed}"
    );
    // The good session after it was still ingested.
    let lib = mp_library::store::Library::new(dir.join("lib"));
    let samples: usize = lib
        .files()
        .expect("library files")
        .iter()
        .map(|f| mp_library::store::read_file(f).expect("samples").len())
        .sum();
    assert_eq!(samples, 3, "{log}");
}

/// `--inspect` over a batch: an unreadable input is named and the inputs
/// after it are still inspected; the exit status says one failed.
#[test]
fn inspect_goes_on_past_an_unreadable_input() {
    let (dir, good) = dir_with_session("inspect", 5);
    let gone = dir.join("gone.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_mp-ingest"))
        .arg("--inspect")
        .arg(&gone)
        .arg(&good)
        .output()
        .expect("run mp-ingest");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("gone.mcap"), "{stderr}");
    assert!(
        stdout.contains("keyframes (") && stdout.contains("step 1 pick"),
        "the good input after it was inspected: {stdout}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A recording that fails for a plain reason (a profile naming cameras it
/// does not have) is not called damaged: only lost bytes are damage, not
/// every warning that came before the failure.
#[test]
fn a_failure_after_a_harmless_warning_is_not_called_damage() {
    let (dir, good) = dir_with_session("plain-failure", 6);
    let profile = dir.join("wrong.toml");
    std::fs::write(
        &profile,
        "[cameras.top]\ncolor = \"/top/rgb\"\ndepth = \"/top/depth\"\ninfo = \"/top/info\"\nmask = \"/top/seg\"\n",
    )
    .expect("profile");
    let (code, log) = ingest(&dir.join("lib"), &profile, &good);
    assert!(!code, "{log}");
    assert!(log.contains("/top/"), "the cause is the missing topics: {log}");
    assert!(!log.contains("is damaged"), "{log}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_same_recording_twice_in_a_batch_is_ingested_once() {
    let (dir, session) = dir_with_session("twice", 6);
    let copy = dir.join("copy.mcap");
    std::fs::copy(&session, &copy).expect("copy");
    let (code, log) = ingest_batch(&dir.join("lib"), &[&session, &copy]);
    assert_eq!(code, Some(0), "{log}");
    assert!(log.contains("already in the library"), "{log}");
    let lib = mp_library::store::Library::new(dir.join("lib"));
    assert_eq!(lib.files().expect("files").len(), 1, "{log}");
}

#[test]
fn an_error_says_its_cause_once() {
    let (code, log) = ingest_batch(Path::new("/etc/passwd/lib"), &[Path::new("x.mcap")]);
    assert_eq!(code, Some(1), "{log}");
    let line = log
        .lines()
        .find(|l| l.starts_with("mp-ingest:"))
        .expect("an error line");
    assert!(line.contains("/etc/passwd/lib"), "{line}");
    assert_eq!(
        line.matches("os error").count(),
        1,
        "the cause said twice: {line}"
    );
}

/// A flipped byte in the chunk that holds the task: the error says the
/// recording is damaged, not only that the task is missing.
#[test]
fn a_damaged_chunk_is_named_as_the_cause() {
    let (dir, session) = dir_with_session("flipped", 8);
    let mut bytes = std::fs::read(&session).expect("read");
    let summary = mcap::Summary::read(&bytes).expect("summary").expect("indexed");
    let first = summary
        .chunk_indexes
        .iter()
        .min_by_key(|c| c.message_start_time)
        .expect("a chunk");
    let at = (first.chunk_start_offset + first.chunk_length / 2) as usize;
    bytes[at] ^= 0x5a;
    let bad = dir.join("flipped.mcap");
    std::fs::write(&bad, &bytes).expect("write");
    let (code, log) = ingest_batch(&dir.join("lib"), &[&bad]);
    assert_eq!(code, Some(2), "{log}");
    let line = log
        .lines()
        .find(|l| l.trim_start().starts_with("skipped:"))
        .expect("the input's error line");
    assert!(
        line.contains("no task") && line.contains("damaged chunk"),
        "{line}"
    );
}

/// Uncompressed chunks carry a CRC too: a flipped byte in one (an image's
/// pixels) costs that chunk with a warning, instead of being ingested.
#[test]
fn a_flipped_byte_in_an_uncompressed_chunk_is_caught_by_its_crc() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("mp-ingest-crc");
    let _ = std::fs::remove_dir_all(&dir);
    let task = mp_datasets::tasks::task("phone-on-base").expect("task");
    let opts = Options {
        uncompressed: true,
        ..Options::default()
    };
    let session = generate(&task, 9, &opts, &dir).expect("session");
    let mut bytes = std::fs::read(&session).expect("read");
    let summary = mcap::Summary::read(&bytes).expect("summary").expect("indexed");
    let c = &summary.chunk_indexes[summary.chunk_indexes.len() / 2];
    bytes[(c.chunk_start_offset + c.chunk_length / 2) as usize] ^= 0x01;
    std::fs::write(&session, &bytes).expect("write");
    let s = mp_ingest::Session::open(&session, &mp_ingest::Profile::default()).expect("open");
    assert!(
        s.warnings.iter().any(|w| w.contains("CRC mismatch")),
        "{:?}",
        s.warnings
    );
    let _ = std::fs::remove_dir_all(&dir);
}
