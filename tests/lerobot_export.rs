//! `mp_ingest::lerobot`: synthetic sessions exported as a LeRobot v3.0
//! dataset, read back with arrow and checked against the recordings
//! themselves (their messages, their TF, their keyframes).

use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{Float32Type, Int64Type};
use mp_datasets::session::{Options, generate};
use mp_ingest::lerobot::{ExportError, Exporter, Options as ExportOptions};
use mp_ingest::{Profile, Session, keyframes};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("lerobot-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sessions(dir: &Path, n: u64) -> Vec<PathBuf> {
    let task = mp_datasets::tasks::task("phone-on-base").unwrap();
    let opts = Options {
        width: 160,
        height: 128,
        ..Options::default()
    };
    (0..n).map(|s| generate(&task, s, &opts, dir).unwrap()).collect()
}

fn read(path: &Path) -> (Vec<RecordBatch>, usize) {
    let f = std::fs::File::open(path).unwrap();
    let b = ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
    let groups = b.metadata().num_row_groups();
    (b.build().unwrap().map(|r| r.unwrap()).collect(), groups)
}

fn column_f32(batches: &[RecordBatch], name: &str) -> Vec<Vec<f32>> {
    let mut out = Vec::new();
    for b in batches {
        let col = b.column_by_name(name).unwrap();
        match col.data_type() {
            arrow::datatypes::DataType::Float32 => out.extend(
                col.as_primitive::<Float32Type>()
                    .values()
                    .iter()
                    .map(|v| vec![*v]),
            ),
            _ => {
                let l = col.as_fixed_size_list();
                for i in 0..l.len() {
                    out.push(l.value(i).as_primitive::<Float32Type>().values().to_vec());
                }
            }
        }
    }
    out
}

fn column_i64(batches: &[RecordBatch], name: &str) -> Vec<i64> {
    batches
        .iter()
        .flat_map(|b| {
            b.column_by_name(name)
                .unwrap()
                .as_primitive::<Int64Type>()
                .values()
                .to_vec()
        })
        .collect()
}

/// The colour image of `topic` the recording holds at or before `t`.
fn recorded_rgb_before(path: &Path, topic: &str, t: u64) -> (u64, Vec<u8>) {
    let bytes = std::fs::read(path).unwrap();
    let mut best: Option<(u64, Vec<u8>)> = None;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == topic && m.log_time <= t && best.as_ref().is_none_or(|b| m.log_time > b.0) {
            let schema = m.channel.schema.as_ref().unwrap().name.clone();
            let msg = mp_ingest::images::parse(&schema, &m.channel.message_encoding, &[], &m.data).unwrap();
            let rgb = mp_ingest::images::rgb(&msg).unwrap();
            best = Some((m.log_time, rgb.pixels.iter().flatten().copied().collect()));
        }
    }
    best.unwrap()
}

#[test]
fn frames_states_images_and_keyframes_come_from_the_recording() {
    let dir = tmp("frames");
    let logs = sessions(&dir, 2);
    let out = dir.join("ds");
    let mut ex = Exporter::create(&out, false, ExportOptions::default()).unwrap();
    let profile = Profile::default();
    let mut calls = 0;
    for l in &logs {
        ex.add(l, &profile, &mut |_, _| calls += 1).unwrap();
    }
    let written = ex.finish().unwrap();
    assert_eq!(written.episodes, 2);
    assert!(calls >= 2, "progress is reported per row group");

    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap()).unwrap();
    let fps = info["fps"].as_u64().unwrap();
    assert_eq!(fps, 5, "the cameras' rate is the default");
    assert_eq!(
        info["features"]["observation.images.front"]["shape"],
        serde_json::json!([128, 160, 3])
    );

    let s = Session::open(&logs[1], &profile).unwrap();
    let (batches, groups) = read(&out.join("data/chunk-000/file-001.parquet"));
    let n: usize = batches.iter().map(|b| b.num_rows()).sum();
    assert!(
        groups >= n.div_ceil(32),
        "{groups} row groups for {n} rows: not streamed"
    );
    assert_eq!(
        column_i64(&batches, "index")[0] as usize,
        written.frames - n,
        "the second episode's rows follow the first's"
    );
    let ts = column_f32(&batches, "timestamp");
    let state = column_f32(&batches, "observation.state");
    let action = column_f32(&batches, "action");
    for k in 0..n {
        assert_eq!(ts[k][0], (k as f64 / fps as f64) as f32);
        if k + 1 < n {
            assert_eq!(action[k], state[k + 1]);
        }
    }
    // Frame k's state is the TCP at tick k: recover the clock's start
    // from the first frame's camera image (a tick is never before the
    // image it shows) and compare the TF there.
    let cam = "/front/color/image_raw";
    let stamps = &s.image_stamps[cam];
    let images = batches[0]
        .column_by_name("observation.images.front")
        .unwrap()
        .as_struct();
    let png0 = images
        .column_by_name("bytes")
        .unwrap()
        .as_binary::<i32>()
        .value(0);
    let decoded0 = image::load_from_memory(png0).unwrap().to_rgb8().into_raw();
    let first = stamps
        .iter()
        .find(|&&t| recorded_rgb_before(&logs[1], cam, t).1 == decoded0)
        .copied()
        .unwrap();
    let period = 1_000_000_000 / fps;
    for k in [0usize, n / 3, n - 1] {
        // The tick lies within half a frame after the image it took.
        let image_t = first + k as u64 * period;
        let b = k / batches[0].num_rows();
        let r = k % batches[0].num_rows();
        let col = batches[b]
            .column_by_name("observation.images.front")
            .unwrap()
            .as_struct();
        let png = col.column_by_name("bytes").unwrap().as_binary::<i32>().value(r);
        let got = image::load_from_memory(png).unwrap().to_rgb8().into_raw();
        let (at, want) = recorded_rgb_before(&logs[1], cam, image_t + period / 2);
        assert_eq!(got, want, "frame {k}: the PNG is not the image recorded at {at}");
        let tcp = s.tf.lookup("world", "tcp", at).unwrap().translation.vector;
        let p = &state[k];
        assert!(
            ((p[0] as f64 - tcp.x).powi(2) + (p[1] as f64 - tcp.y).powi(2) + (p[2] as f64 - tcp.z).powi(2))
                .sqrt()
                < 0.03,
            "frame {k}: state {p:?} far from the TCP {tcp:?} at its image"
        );
    }
    // One flagged frame per keyframe, and the frames before it point at
    // its TCP pose.
    let (steps, _) = keyframes(&s, &profile).unwrap();
    let flagged: Vec<usize> = column_i64(&batches, "keyframe.is_keyframe")
        .iter()
        .enumerate()
        .filter(|(_, v)| **v == 1)
        .map(|(k, _)| k)
        .collect();
    assert_eq!(flagged.len(), 3 * steps.len());
    let next = column_f32(&batches, "keyframe.next_pose");
    let phase = column_i64(&batches, "keyframe.phase");
    for (k, kf) in flagged
        .iter()
        .zip([&steps[0].pick, &steps[0].preplace, &steps[0].place])
    {
        let want = kf.tcp.translation.vector;
        let got = &next[k - 1];
        assert!((got[0] as f64 - want.x).abs() < 1e-5 && (got[2] as f64 - want.z).abs() < 1e-5);
        assert_eq!(
            phase[*k],
            1 + kf.phase as i64,
            "phase at the {} frame",
            kf.phase.name()
        );
        assert!(phase[k - 1] < phase[*k]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A copy of `src` without `topic`'s messages in `[from, to)` seconds.
fn drop_messages(src: &Path, dst: &Path, topic: &str, from: f64, to: f64) {
    let bytes = std::fs::read(src).unwrap();
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .create(std::io::BufWriter::new(std::fs::File::create(dst).unwrap()))
        .unwrap();
    let mut start = None;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let t0 = *start.get_or_insert(m.log_time);
        let rel = (m.log_time - t0) as f64 * 1e-9;
        if m.channel.topic == topic && (from..to).contains(&rel) {
            continue;
        }
        w.write(&m).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn a_gap_or_a_damaged_session_is_named_and_the_rest_are_exported_whole() {
    let dir = tmp("bad");
    let logs = sessions(&dir, 2);
    let gapped = dir.join("gapped.mcap");
    drop_messages(&logs[1], &gapped, "/left/color/image_raw", 4.0, 5.0);
    let cut = dir.join("cut.mcap");
    let bytes = std::fs::read(&logs[1]).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let not_mcap = dir.join("notes.mcap");
    std::fs::write(&not_mcap, b"not a recording").unwrap();

    let out = dir.join("ds");
    let mut ex = Exporter::create(&out, false, ExportOptions::default()).unwrap();
    let profile = Profile::default();
    ex.add(&logs[0], &profile, &mut |_, _| {}).unwrap();
    let e = ex.add(&gapped, &profile, &mut |_, _| {}).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, ExportError::Clock { .. }), "{msg}");
    assert!(
        msg.contains("gapped.mcap") && msg.contains("/left/color/image_raw") && msg.contains("t = 4."),
        "{msg}"
    );
    let e = ex
        .add(&not_mcap, &profile, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("notes.mcap"), "{e}");
    // A cut-off recording exports what it holds, or fails naming itself:
    // never a half episode in the dataset.
    let cut_result = ex.add(&cut, &profile, &mut |_, _| {});
    if let Err(e) = &cut_result {
        assert!(e.to_string().contains("cut.mcap"), "{e}");
    }
    ex.add(&logs[1], &profile, &mut |_, _| {}).unwrap();
    let written = ex.finish().unwrap();
    let expected = 2 + usize::from(cut_result.is_ok());
    assert_eq!(written.episodes, expected);
    // Exactly the exported episodes' files, nothing partial, nothing staged.
    let data: Vec<String> = std::fs::read_dir(out.join("data/chunk-000"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(data.len(), expected, "{data:?}");
    assert!(data.iter().all(|f| f.ends_with(".parquet")), "{data:?}");
    let stray: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains("partial"))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");
    let frames: usize = (0..expected)
        .map(|i| {
            read(&out.join(format!("data/chunk-000/file-{i:03}.parquet")))
                .0
                .iter()
                .map(|b| b.num_rows())
                .sum::<usize>()
        })
        .sum();
    assert_eq!(frames, written.frames);

    // The dataset is not overwritten unless asked, and a batch where
    // everything fails leaves the old one as it was.
    assert!(matches!(
        Exporter::create(&out, false, ExportOptions::default()),
        Err(ExportError::Exists { .. })
    ));
    let mut again = Exporter::create(&out, true, ExportOptions::default()).unwrap();
    assert!(again.add(&not_mcap, &profile, &mut |_, _| {}).is_err());
    assert!(matches!(again.finish(), Err(ExportError::Empty { .. })));
    let info = std::fs::read_to_string(out.join("meta/info.json")).unwrap();
    assert!(
        info.contains(&format!("\"total_episodes\": {expected}")),
        "{info}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_episode_at_another_rate_or_with_other_cameras_does_not_join_the_dataset() {
    let dir = tmp("mismatch");
    let task = mp_datasets::tasks::task("phone-on-base").unwrap();
    let small = Options {
        width: 160,
        height: 128,
        ..Options::default()
    };
    let a = generate(&task, 0, &small, &dir.join("a")).unwrap();
    let two = Options {
        cameras: 2,
        ..small.clone()
    };
    let b = generate(&task, 1, &two, &dir.join("b")).unwrap();
    let out = dir.join("ds");
    let mut ex = Exporter::create(
        &out,
        false,
        ExportOptions {
            fps: Some(10),
            ..ExportOptions::default()
        },
    )
    .unwrap();
    let profile = Profile::default();
    // 5 Hz cameras at 10 frames a second: every other tick would repeat a
    // frame a full period old.
    let e = ex.add(&a, &profile, &mut |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("lower --fps"), "{e}");
    drop(ex);
    assert!(!out.exists());
    let mut ex = Exporter::create(&out, false, ExportOptions::default()).unwrap();
    ex.add(&a, &profile, &mut |_, _| {}).unwrap();
    let e = ex.add(&b, &profile, &mut |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("cameras") && e.contains("front, left, right"), "{e}");
    ex.finish().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
