//! Engine properties that do not depend on accuracy statistics: colored
//! ICP's photometric term, determinism across thread counts, typed errors.

use mp_datasets::pairs::make_pair;
use mp_infer::registration::icp::{IcpConfig, icp_level};
use mp_infer::registration::{PreparedCloud, RegistrationConfig, RegistrationError, register};
use mp_library::{CloudError, PointCloud, Pose};

/// A flat 30×30 cm plane with a smooth texture (wavelength 6 cm).
fn textured_plane(half: f32, step: f32) -> PointCloud {
    let mut c = PointCloud::default();
    let mut colors = Vec::new();
    let k = 2.0 * std::f32::consts::PI / 0.06;
    let n = (2.0 * half / step) as i32;
    for i in 0..=n {
        for j in 0..=n {
            let (x, y) = (-half + i as f32 * step, -half + j as f32 * step);
            c.points.push([x, y, 0.0]);
            let v = 0.5 + 0.5 * (k * x).sin() * (k * y).cos();
            let g = (40.0 + 200.0 * v) as u8;
            colors.push([g, g, g]);
        }
    }
    c.colors = Some(colors);
    c
}

#[test]
fn colored_icp_recovers_a_slide_along_a_textured_plane_that_point_to_plane_cannot() {
    let voxel = 0.004;
    let target = textured_plane(0.15, 0.002);
    // The source is the middle of the plane, slid 1 cm along x and 0.5 cm
    // along y: geometrically it still lies on the target everywhere.
    let mut source = textured_plane(0.08, 0.002);
    for p in &mut source.points {
        p[0] += 0.01;
        p[1] += 0.005;
    }
    let truth = Pose::translation(-0.01, -0.005, 0.0);
    let cfg = RegistrationConfig::for_voxel(voxel);
    let s = PreparedCloud::new(&source, voxel, &cfg.normals, Some([0.0, 0.0, 1.0]), "source").unwrap();
    let t = PreparedCloud::new(&target, voxel, &cfg.normals, Some([0.0, 0.0, 1.0]), "target").unwrap();
    let run = |use_color: bool| {
        let icp = IcpConfig {
            use_color,
            max_iterations: [60, 60, 60],
            ..IcpConfig::for_voxel(voxel)
        };
        let mut pose = Pose::identity();
        for k in 0..3 {
            let d = icp.max_correspondence_distance[k];
            pose = icp_level(
                &s.level(k).as_source(),
                &t.level(k).as_target(d),
                &pose,
                d,
                icp.max_iterations[k],
                &icp,
            )
            .0;
        }
        (pose.translation.vector - truth.translation.vector).norm()
    };
    let colored = run(true);
    let plane = run(false);
    assert!(colored < 0.001, "colored ICP left {:.2} mm", colored * 1e3);
    assert!(
        plane > 0.009,
        "point-to-plane should not see the slide, moved to {:.2} mm",
        plane * 1e3
    );
}

#[test]
fn same_seed_gives_bitwise_identical_results_on_one_and_two_threads() {
    let cfg = RegistrationConfig::default();
    for (shape, seed) in [("bracket", 1), ("block", 2), ("mug", 3)] {
        let p = make_pair(shape, seed, 0.001).unwrap();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| register(&p.source, &p.target, &cfg, 42).unwrap())
        };
        let (a, b) = (run(1), run(2));
        let bits = |r: &mp_infer::registration::Registration| {
            r.transform
                .to_homogeneous()
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&a), bits(&b), "{shape}: transforms differ");
        assert_eq!(a.fitness.to_bits(), b.fitness.to_bits());
        assert_eq!(a.ransac_iterations, b.ransac_iterations);
        // And a different seed is allowed to differ, but still runs.
        let c = register(&p.source, &p.target, &cfg, 43).unwrap();
        assert!(c.fitness > 0.0);
    }
}

#[test]
fn bad_input_gets_a_typed_error_not_a_panic() {
    let good = make_pair("bracket", 0, 0.0).unwrap().target;
    let cfg = RegistrationConfig::default();
    let empty = PointCloud::default();
    assert_eq!(
        register(&empty, &good, &cfg, 0).unwrap_err(),
        RegistrationError::Cloud(CloudError::Empty { what: "source" })
    );
    let two = PointCloud::from_points(vec![[0.0; 3], [0.01, 0.0, 0.0]]);
    assert!(matches!(
        register(&good, &two, &cfg, 0),
        Err(RegistrationError::Cloud(CloudError::TooFewPoints {
            what: "target",
            got: 2,
            ..
        }))
    ));
    let mut nan = good.clone();
    nan.points[10][1] = f32::NAN;
    assert!(matches!(
        register(&nan, &good, &cfg, 0),
        Err(RegistrationError::Cloud(CloudError::NonFinite { index: 10, .. }))
    ));
    let mut inf = good.clone();
    inf.points[3][2] = f32::INFINITY;
    assert!(matches!(
        register(&good, &inf, &cfg, 0),
        Err(RegistrationError::Cloud(CloudError::NonFinite { index: 3, .. }))
    ));
    for v in [0.0, -0.004, f64::NAN] {
        let c = RegistrationConfig {
            voxel: v,
            ..RegistrationConfig::default()
        };
        assert!(matches!(
            register(&good, &good, &c, 0),
            Err(RegistrationError::InvalidVoxel(_))
        ));
    }
    // Stages that need normals say so when a caller hands them none.
    let bare = PointCloud::from_points(vec![[0.0; 3]; 5]);
    assert_eq!(
        mp_infer::registration::icp::refine_point_to_plane(&bare, &bare, &Pose::identity(), 0.01, 10)
            .unwrap_err(),
        RegistrationError::Cloud(CloudError::MissingNormals { what: "target" })
    );
    // Degenerate but valid: three collinear points, identical clouds.
    let line = PointCloud::from_points(vec![[0.0; 3], [0.01, 0.0, 0.0], [0.02, 0.0, 0.0]]);
    let r = register(&line, &line, &cfg, 0).unwrap();
    assert!(r.transform.translation.vector.iter().all(|v| v.is_finite()));
}

/// The model's points in a frame where `truth` maps them back onto it.
fn seen_from(model: &PointCloud, truth: &Pose) -> Vec<[f32; 3]> {
    model
        .points
        .iter()
        .map(|p| {
            let q = truth.inverse() * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect()
}

fn assert_within_2mm_1deg(truth: &Pose, found: &Pose) {
    let e = truth.inverse() * found;
    assert!(
        e.translation.vector.norm() < 0.002 && e.rotation.angle().to_degrees() < 1.0,
        "{} m, {}°",
        e.translation.vector.norm(),
        e.rotation.angle().to_degrees()
    );
}

/// Seeds that agree stop early: on a clean, fully overlapping pair the
/// first two RANSAC guesses land on one mode, so the other three seeds are
/// never drawn, and the answer is the one all five seeds give. Off, every
/// seed runs.
#[test]
fn seeds_that_agree_stop_early_with_the_same_answer() {
    let model = make_pair("bracket", 1, 0.0).unwrap().target;
    let truth = Pose::from_parts(
        nalgebra::Translation3::new(0.03, -0.02, 0.01),
        nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.2, 0.9),
    );
    let moved = PointCloud {
        points: seen_from(&model, &truth),
        ..model.clone()
    };
    let on = RegistrationConfig::default();
    let off = RegistrationConfig {
        stop_when_seeds_agree: false,
        ..RegistrationConfig::default()
    };
    let run = |cfg: &RegistrationConfig| {
        let s = PreparedCloud::new(&moved, cfg.voxel, &cfg.normals, None, "source").unwrap();
        let t = PreparedCloud::new(&model, cfg.voxel, &cfg.normals, None, "target").unwrap();
        mp_infer::registration::register_seeds(&s, &t, cfg, &[0, 1, 2, 3, 4])
    };
    let (early, all) = (run(&on), run(&off));
    assert!(
        early.ransac_iterations < all.ransac_iterations,
        "{} vs {} hypotheses",
        early.ransac_iterations,
        all.ransac_iterations
    );
    for r in [&early, &all] {
        assert_within_2mm_1deg(&truth, &r.transform);
    }
}

/// A large source whose RANSAC seeds agree skips the multi-start that its
/// low fitness alone would call for (part of it is seen only by the
/// source, as a one-sided view of a large placement sees what the demo's
/// did not), and lands where the run with the multi-start lands.
#[test]
fn a_large_source_whose_seeds_agree_skips_the_multistart() {
    let model = make_pair("bracket", 1, 0.0).unwrap().target;
    let truth = Pose::from_parts(
        nalgebra::Translation3::new(0.02, 0.01, -0.01),
        nalgebra::UnitQuaternion::from_euler_angles(-0.2, 0.1, 0.6),
    );
    let mut points = seen_from(&model, &truth);
    // A 6 × 6 cm slab 10 cm away, at 2 mm spacing: about a fifth of the source.
    let n = points.len();
    for i in 0..30 {
        for j in 0..30 {
            points.push([0.1 + 0.002 * i as f32, 0.002 * j as f32, 0.1]);
        }
    }
    let source = PointCloud {
        points,
        colors: None,
        normals: None,
    };
    let trusting = RegistrationConfig::default();
    let mut doubting = RegistrationConfig::default();
    doubting.multistart.trust_agreeing_seeds_above = usize::MAX;
    let run = |cfg: &RegistrationConfig| {
        let s = PreparedCloud::new(&source, cfg.voxel, &cfg.normals, None, "source").unwrap();
        let t = PreparedCloud::new(&model, cfg.voxel, &cfg.normals, None, "target").unwrap();
        assert!(
            s.level(1).points().len()
                >= RegistrationConfig::default()
                    .multistart
                    .trust_agreeing_seeds_above,
            "the source must be large"
        );
        mp_infer::registration::register_seeds(&s, &t, cfg, &[0, 1, 2, 3, 4])
    };
    let (trusted, doubted) = (run(&trusting), run(&doubting));
    assert!(
        doubted.fitness < trusting.multistart.below_fitness,
        "fitness {}",
        doubted.fitness
    );
    assert!(doubted.multistart, "a low fitness runs the multi-start");
    assert!(!trusted.multistart, "agreeing seeds on {n} points are trusted");
    for r in [&trusted, &doubted] {
        assert_within_2mm_1deg(&truth, &r.transform);
    }
}

/// A 3 cm cube's visible faces (top and four sides), 1 mm apart.
fn cube_faces(half: f32) -> PointCloud {
    let mut points = Vec::new();
    let n = (2.0 * half / 0.001) as i32;
    for i in 0..=n {
        for j in 0..=n {
            let (u, v) = (-half + i as f32 * 0.001, -half + j as f32 * 0.001);
            points.push([u, v, 2.0 * half]);
            let z = half + v;
            points.push([half, u, z]);
            points.push([-half, u, z]);
            points.push([u, half, z]);
            points.push([u, -half, z]);
        }
    }
    PointCloud::from_points(points)
}

/// A resting part stays level: a cube whose top face is seen on a 4°
/// slope (a stereo rig's correlated depth noise) fits tipped when every
/// rotation is free, and level with the vertical prior, its centre still
/// where it is. The same registration with levelling off tips by over a
/// degree, so the test sees the levelling, not the prior's search.
#[test]
fn a_resting_part_tilted_by_depth_noise_is_levelled() {
    let target = cube_faces(0.015);
    let truth = Pose::from_parts(
        nalgebra::Translation3::new(0.03, -0.02, 0.0),
        nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), 0.4),
    );
    let mut source = PointCloud::from_points(seen_from(&target, &truth));
    // The top face (the source's highest points) sloped 4° about the
    // source's own x axis through its centre.
    let (c, k) = (
        truth.inverse() * nalgebra::Point3::new(0.0, 0.0, 0.03),
        4f64.to_radians().tan(),
    );
    for p in &mut source.points {
        if (p[2] as f64 - c.z).abs() < 1e-4 {
            p[2] += (k * (p[1] as f64 - c.y)) as f32;
        }
    }
    let up = RegistrationConfig {
        up: Some([0.0, 0.0, 1.0]),
        level_below: 10.0,
        ..RegistrationConfig::for_voxel(0.004)
    };
    let tilt = |p: &Pose| {
        (p.rotation * nalgebra::Vector3::z())
            .angle(&nalgebra::Vector3::z())
            .to_degrees()
    };
    let free = register(
        &source,
        &target,
        &RegistrationConfig {
            level_below: 0.0,
            ..up.clone()
        },
        0,
    )
    .unwrap();
    let level = register(&source, &target, &up, 0).unwrap();
    assert!(
        tilt(&free.transform) > 1.0,
        "unlevelled: tipped {:.2}°",
        tilt(&free.transform)
    );
    assert!(
        tilt(&level.transform) < 1e-6,
        "levelled: tipped {:.2e}°",
        tilt(&level.transform)
    );
    // Yaw (up to the cube's quarter turns) and the centre as the truth
    // has them.
    let centre = nalgebra::Point3::new(0.0, 0.0, 0.015);
    let src_centre = truth.inverse() * centre;
    let off = (level.transform * src_centre - centre).norm();
    let turn = (truth.inverse() * level.transform).rotation.angle().to_degrees() % 90.0;
    let yaw = turn.min(90.0 - turn);
    assert!(
        off < 0.0015 && yaw < 1.0,
        "levelled: centre {:.2} mm off, yaw {yaw:.2}°",
        off * 1e3
    );
}
