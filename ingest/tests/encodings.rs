//! The same scene recorded raw, with image_transport's compressed topics,
//! and with Foxglove's schemas must ingest to the same demo samples:
//! exactly on geometry where the codec is lossless, within jpeg's error on
//! colour.

use std::path::{Path, PathBuf};

use mp_datasets::session::{Options, generate};
use mp_ingest::{Profile, Session};
use mp_library::DemoSample;

fn small() -> Options {
    Options {
        cameras: 2,
        width: 128,
        height: 128,
        ..Options::default()
    }
}

fn profile_beside(mcap: &Path) -> Profile {
    let p = mcap.with_extension("profile.toml");
    if p.exists() {
        Profile::load(&p).expect("profile")
    } else {
        Profile::default()
    }
}

fn samples(mcap: &Path) -> Vec<DemoSample> {
    let profile = profile_beside(mcap);
    let s = Session::open(mcap, &profile).expect("open");
    assert!(s.warnings.is_empty(), "{}: {:?}", mcap.display(), s.warnings);
    assert_eq!(s.cameras.len(), 2, "{}", mcap.display());
    mp_ingest::demos::demonstration(&s, &profile, None, "x", "x", 0)
        .expect("demonstration")
        .samples
}

fn record(dir: &Path, name: &str, opts: Options) -> PathBuf {
    let t = mp_datasets::tasks::task("plug-charger").expect("task");
    generate(&t, 7, &opts, &dir.join(name)).expect("generate")
}

/// Mean distance from each point of `a` to the nearest of `b`.
fn mean_nearest(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let near = |p: &[f32; 3]| {
        b.iter()
            .map(|q| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>())
            .fold(f32::INFINITY, f32::min)
            .sqrt() as f64
    };
    a.iter().map(near).sum::<f64>() / a.len().max(1) as f64
}

fn mean_colour_error(a: &DemoSample, b: &DemoSample) -> f64 {
    let (ca, cb) = (
        a.part_b.colors.as_ref().expect("colours"),
        b.part_b.colors.as_ref().expect("colours"),
    );
    let sum: f64 = ca
        .iter()
        .zip(cb)
        .flat_map(|(x, y)| (0..3).map(move |k| (x[k] as f64 - y[k] as f64).abs()))
        .sum();
    sum / (3 * ca.len()) as f64
}

#[test]
fn compressed_and_foxglove_sessions_ingest_to_the_same_samples() {
    let dir = std::env::temp_dir().join(format!("mp-ingest-encodings-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let raw = samples(&record(&dir, "raw", small()));
    assert_eq!(raw.len(), 3);
    let variants = [
        (
            "compressed",
            Options {
                compressed: true,
                ..small()
            },
        ),
        (
            "foxglove",
            Options {
                foxglove: true,
                ..small()
            },
        ),
        (
            "foxglove-compressed",
            Options {
                foxglove: true,
                compressed: true,
                ..small()
            },
        ),
    ];
    for (name, opts) in variants {
        let lossy = opts.compressed;
        let got = samples(&record(&dir, name, opts));
        assert_eq!(got.len(), raw.len(), "{name}");
        for (x, y) in raw.iter().zip(&got) {
            assert_eq!(x.key, y.key, "{name}");
            // 16-bit depth in png and the masks are lossless: the same points.
            assert_eq!(x.part_b.points, y.part_b.points, "{name} {}", x.key);
            assert_eq!(x.part_a.points, y.part_a.points, "{name} {}", x.key);
            assert_eq!(x.t_a, y.t_a, "{name}");
            assert_eq!(x.t_b, y.t_b, "{name}");
            let e = mean_colour_error(x, y);
            if lossy {
                // jpeg at quality 90 on flat-coloured parts: a few levels.
                assert!(e > 0.0 && e < 6.0, "{name} {}: mean colour error {e}", x.key);
            } else {
                assert_eq!(e, 0.0, "{name} {}", x.key);
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// 32FC1 depth through compressedDepth is quantised as inverse depth: the
/// points move by at most a quantisation step (d²/A ≈ 0.1 mm at 1 m).
#[test]
fn float_depth_through_compressed_depth_keeps_the_surface() {
    let dir = std::env::temp_dir().join(format!("mp-ingest-cdepth-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let float = Options {
        depth_encoding: "32FC1".into(),
        ..small()
    };
    let raw = samples(&record(&dir, "raw", float.clone()));
    let got = samples(&record(
        &dir,
        "comp",
        Options {
            compressed: true,
            ..float
        },
    ));
    for (x, y) in raw.iter().zip(&got) {
        let d = mean_nearest(&y.part_b.points, &x.part_b.points);
        assert!(d < 0.001, "{}: {d} m", x.key);
        let n = (x.part_b.points.len() as f64, y.part_b.points.len() as f64);
        assert!((n.0 - n.1).abs() <= 0.02 * n.0, "{}: {n:?}", x.key);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A profile names compressed and Foxglove topics like raw ones.
#[test]
fn profiles_name_compressed_and_foxglove_topics() {
    let dir = std::env::temp_dir().join(format!("mp-ingest-enc-profile-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let named = Options {
        profile: true,
        ..small()
    };
    let raw = samples(&record(&dir, "raw", named.clone()));
    let fox = record(
        &dir,
        "fox",
        Options {
            foxglove: true,
            compressed: true,
            ..named
        },
    );
    let text = std::fs::read_to_string(fox.with_extension("profile.toml")).expect("profile");
    assert!(
        text.contains("/compressedDepth\"") && text.contains("gripper_topic"),
        "{text}"
    );
    let got = samples(&fox);
    assert_eq!(raw.len(), got.len());
    for (x, y) in raw.iter().zip(&got) {
        assert_eq!(x.part_b.points, y.part_b.points, "{}", x.key);
        assert_eq!(x.t_b, y.t_b, "{}", x.key);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
