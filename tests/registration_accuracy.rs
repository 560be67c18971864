//! Accuracy of the registration engine on synthetic clouds with known
//! truth: sampled colored meshes, 1 mm noise, random SE(3) poses.

use mp_datasets::pairs::make_pair;
use mp_datasets::views::{add_noise, random_pose};
use mp_datasets::{Rng, shape};
use mp_infer::registration::{RegistrationConfig, register};
use mp_library::Pose;
use mp_library::pose::pose_error;

/// (translation m, rotation °) of `estimate` against `truth`, measured in
/// the target frame so the error does not grow with distance to the origin.
fn error(truth: &Pose, estimate: &Pose) -> (f64, f64) {
    pose_error(&(truth * estimate.inverse()), &Pose::identity())
}

fn success_rate(
    cases: impl Iterator<Item = (mp_library::PointCloud, mp_library::PointCloud, Pose)>,
    max_degrees: f64,
) -> (usize, usize, String) {
    let cfg = RegistrationConfig::default();
    let (mut ok, mut n, mut fails) = (0, 0, String::new());
    for (k, (s, t, truth)) in cases.enumerate() {
        let r = register(&s, &t, &cfg, 0).expect("valid clouds");
        let (te, re) = error(&truth, &r.transform);
        n += 1;
        if re < max_degrees && te < 0.002 {
            ok += 1;
        } else {
            fails += &format!(
                " case{k}: {re:.2}° {:.2} mm fit {:.3} ({});",
                te * 1e3,
                r.fitness,
                r.strategy
            );
        }
    }
    (ok, n, fails)
}

/// Two independent surface samples of the same object (so no point is
/// shared), one noisy and moved: the engine must find the motion.
#[test]
fn independent_samples_register_within_one_degree_and_two_millimetres() {
    let shapes = ["mug", "bracket", "drill"];
    let cases = (0..60u64).map(|seed| {
        let m = shape(shapes[seed as usize % 3]).expect("known shape");
        let mut rng = Rng::new(seed);
        let target = m.sample(20_000, &mut rng);
        let mut source = m.sample(20_000, &mut rng);
        add_noise(&mut source, 0.001, &mut rng);
        let g = random_pose(&mut rng, 0.3);
        (source.transformed(&g), target, g.inverse())
    });
    let (ok, n, fails) = success_rate(cases, 1.0);
    println!("independent samples: {ok}/{n} within 1°/2 mm;{fails}");
    assert!(ok * 100 >= 95 * n, "{ok}/{n} within 1°/2 mm;{fails}");
}

/// One-sided views (a table-top camera's) against the full model: the
/// issue's 95 of 100.
#[test]
fn partial_views_register_within_one_degree_and_two_millimetres() {
    let shapes = ["mug", "bracket", "drill"];
    let cases = (0..100u64).map(|k| {
        let p = make_pair(shapes[k as usize % 3], 100 + k / 3, 0.001).expect("known shape");
        (p.source, p.target, p.truth)
    });
    let (ok, n, fails) = success_rate(cases, 1.0);
    println!("partial views: {ok}/{n} within 1°/2 mm;{fails}");
    assert!(ok * 100 >= 95 * n, "{ok}/{n} within 1°/2 mm;{fails}");
}

/// A 2.5 cm block (~100 points at 4 mm) seen from one side. With 1 mm noise
/// on a 12 mm lever arm, 1° is below what the data pins down (a from-truth
/// ICP settles 0.5-1.5° away), so the bar here is 5°.
#[test]
fn small_objects_register_within_five_degrees_and_two_millimetres() {
    let cases = (0..20u64).map(|k| {
        let p = make_pair("block", 200 + k, 0.001).expect("known shape");
        (p.source, p.target, p.truth)
    });
    let (ok, n, fails) = success_rate(cases, 5.0);
    println!("small objects: {ok}/{n} within 5°/2 mm;{fails}");
    assert!(ok * 100 >= 90 * n, "{ok}/{n} within 5°/2 mm;{fails}");
}
