//! The registration failures seen on another simulator's table-top clouds,
//! reproduced on generated ones: a square bar seen from one side, a small
//! cube with depth noise, a mug whose handle is a few percent of its
//! points, and lighting that changes between the two recordings.
//!
//! Each case is the same object upright on a table in two episodes, a
//! random turn about the vertical and a shift apart, a few percent larger
//! or smaller in one of them (another instance, another segmentation),
//! seen by the same table-top cameras under the same fixed light (so the
//! shading stays with the world while the object turns), fused and
//! voxelised at 4 mm, as Match Policy's clouds are. Errors are measured
//! against the closest pose the object's symmetry allows.
//!
//! `MP_FAILURE_CASES_OUT=DIR` also writes every case as a pair set
//! (`registration-bench DIR/<test>` reads it), to run another engine, or
//! another commit's, on exactly these clouds.

use mp_datasets::mesh::Mesh;
use mp_datasets::views::partial_view;
use mp_datasets::{Rng, shape};
use mp_infer::pair_set::cube_turns;
use mp_infer::registration::{RegistrationConfig, register};
use mp_library::{PointCloud, Pose, voxel_downsample};
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};

const VOXEL: f64 = 0.004;

/// The cloud that cameras at `azimuths` (radians, 40° above the table)
/// see of `mesh` scaled by `scale` and placed at `pose`, lit from a fixed
/// direction: each view with depth noise of `sigma` metres along its line
/// of sight, fused and voxelised.
fn observe(mesh: &Mesh, pose: &Pose, scale: f32, azimuths: &[f64], sigma: f64, rng: &mut Rng) -> PointCloud {
    let n = (mesh.area() * 5.0e5).ceil() as usize;
    let mut object = mesh.sample(n, rng);
    // About the object's centre, where both the truth and a registration
    // put it, so that the size difference moves no pose.
    let c = object.centroid().map(|v| v as f32);
    for p in &mut object.points {
        *p = [0, 1, 2].map(|i| c[i] + (p[i] - c[i]) * scale);
    }
    let mut full = object.transformed(pose);
    let light = Vector3::new(0.3, -0.5, 0.8).normalize();
    if let (Some(colors), Some(normals)) = (full.colors.as_mut(), full.normals.as_ref()) {
        for (c, n) in colors.iter_mut().zip(normals) {
            let lambert = (n[0] as f64 * light.x + n[1] as f64 * light.y + n[2] as f64 * light.z).max(0.0);
            *c = c.map(|v| (v as f64 * (0.3 + 0.7 * lambert)).round() as u8);
        }
    }
    let mut fused = PointCloud::default();
    for &az in azimuths {
        let el = 40f64.to_radians();
        let dir = Vector3::new(-az.cos() * el.cos(), -az.sin() * el.cos(), -el.sin());
        let mut view = partial_view(&full, &dir, 0.002);
        for p in &mut view.points {
            let e = sigma * rng.normal();
            for (c, d) in p.iter_mut().zip([dir.x, dir.y, dir.z]) {
                *c += (e * d) as f32;
            }
        }
        view.normals = None;
        fused.extend(&view);
    }
    voxel_downsample(&fused, VOXEL)
}

/// An upright pose: a turn of `yaw` about the vertical, then a shift.
fn upright(yaw: f64, x: f64, y: f64) -> Pose {
    Pose::from_parts(
        Translation3::new(x, y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// (rotation °, translation m at the source centroid) of `estimate`
/// against the closest of `truth · turn` over the object's symmetry
/// `turns` (rotations in the object's frame, which is the target's here).
fn error(
    truth: &Pose,
    object_in_target: &Pose,
    turns: &[UnitQuaternion<f64>],
    estimate: &Pose,
    c: Point3<f64>,
) -> (f64, f64) {
    turns
        .iter()
        .map(|q| {
            let s = object_in_target * Pose::from_parts(Default::default(), *q) * object_in_target.inverse();
            let g = s * truth;
            let r = estimate.rotation.angle_to(&g.rotation).to_degrees();
            let t = (estimate * c - g * c).norm();
            (t / 0.01 + r, r, t)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, r, t)| (r, t))
        .unwrap_or((f64::INFINITY, f64::INFINITY))
}

struct Case {
    source: PointCloud,
    target: PointCloud,
    /// Maps source onto target.
    truth: Pose,
    object_in_target: Pose,
    object_in_source: Pose,
}

/// With `MP_FAILURE_CASES_OUT` set, writes the cases as a pair set under
/// `$MP_FAILURE_CASES_OUT/<name>` (symmetry: `order` turns about the
/// object's z, or a cube).
fn export(name: &str, cases: &[Case], order: Option<u32>, cube: bool) {
    let Ok(root) = std::env::var("MP_FAILURE_CASES_OUT") else {
        return;
    };
    let dir = std::path::Path::new(&root).join(name);
    let rows = |p: &Pose| {
        let m = mp_library::pose::to_row_major(p);
        m.chunks(4).map(|r| r.to_vec()).collect::<Vec<_>>()
    };
    let mut pairs = Vec::new();
    for (k, c) in cases.iter().enumerate() {
        let id = format!("{k:03}");
        std::fs::create_dir_all(dir.join(&id)).expect("output folder");
        mp_library::ply::write_ply(dir.join(&id).join("source.ply"), &c.source).expect("write source");
        mp_library::ply::write_ply(dir.join(&id).join("target.ply"), &c.target).expect("write target");
        pairs.push(serde_json::json!({
            "id": id, "task": name, "object": name,
            "source": format!("{id}/source.ply"), "target": format!("{id}/target.ply"),
            "gt": rows(&c.truth),
            "symmetry": order.map(|n| serde_json::json!({"axis": [0, 0, 1], "order": n})),
            "T_obj_source": rows(&c.object_in_source), "T_obj_target": rows(&c.object_in_target),
            "size_source": if cube { vec![1.0, 1.0, 1.0] } else { vec![1.0] },
        }));
    }
    let text = serde_json::to_string(&serde_json::json!({"pairs": pairs})).expect("json");
    std::fs::write(dir.join("pairs.json"), text).expect("write pairs.json");
}

/// `mesh` (built upright about its own origin) in two episodes.
fn case(mesh: &Mesh, seed: u64, source_cams: usize, sigma: f64) -> Case {
    let mut rng = Rng::new(seed);
    let tau = std::f64::consts::TAU;
    let a = upright(rng.range(0.0, tau), rng.range(-0.1, 0.1), rng.range(-0.1, 0.1));
    let b = upright(rng.range(0.0, tau), rng.range(-0.1, 0.1), rng.range(-0.1, 0.1));
    let az0 = rng.range(0.0, tau);
    let cams = |k: usize, rng: &mut Rng| -> Vec<f64> {
        (0..k)
            .map(|i| az0 + tau * i as f64 / 3.0 + rng.range(-0.3, 0.3))
            .collect()
    };
    let scale = rng.range(0.94, 1.06) as f32;
    let sc = cams(source_cams, &mut rng);
    let source = observe(mesh, &a, scale, &sc, sigma, &mut rng);
    let tc = cams(3, &mut rng);
    let target = observe(mesh, &b, 1.0, &tc, sigma, &mut rng);
    Case {
        source,
        target,
        truth: b * a.inverse(),
        object_in_target: b,
        object_in_source: a,
    }
}

/// Registers every case; returns the successes within (°, m) and a list of
/// the misses.
fn run(cases: &[Case], turns: &[UnitQuaternion<f64>], max_deg: f64, max_m: f64) -> (usize, String) {
    let cfg = RegistrationConfig::for_voxel(VOXEL);
    let mut ok = 0;
    let mut misses = String::new();
    for (k, c) in cases.iter().enumerate() {
        let r = register(&c.source, &c.target, &cfg, 0).expect("valid clouds");
        let centroid = Point3::from(c.source.centroid());
        let (deg, m) = error(&c.truth, &c.object_in_target, turns, &r.transform, centroid);
        if deg < max_deg && m < max_m {
            ok += 1;
        } else {
            misses += &format!(" case{k}: {deg:.1}° {:.1} mm ({});", m * 1e3, r.strategy);
        }
    }
    (ok, misses)
}

fn box_mesh(half: [f64; 3], color: [u8; 3]) -> Mesh {
    let mut m = Mesh::default();
    m.add_box([0.0, 0.0, half[2]], half, color);
    m
}

/// The 8 turns that map a square bar along z onto itself.
fn bar_turns() -> Vec<UnitQuaternion<f64>> {
    let quarter =
        |k: i32| UnitQuaternion::from_axis_angle(&Vector3::z_axis(), k as f64 * std::f64::consts::FRAC_PI_2);
    let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    (0..4).flat_map(|k| [quarter(k), quarter(k) * flip]).collect()
}

/// A 2 × 2 × 7 cm bar standing on the table, seen by one camera (two
/// faces and the top, some 80 points): its long axis must never be
/// confused with a short one, and the poses come out within 5°/5 mm.
#[test]
fn a_square_bar_seen_from_one_side_keeps_its_long_axis() {
    let bar = box_mesh([0.01, 0.01, 0.035], [150, 90, 20]);
    let cases: Vec<Case> = (0..12).map(|k| case(&bar, 300 + k, 1, 0.001)).collect();
    export("bar", &cases, Some(4), false);
    let cfg = RegistrationConfig::for_voxel(VOXEL);
    let mut lying = String::new();
    for (k, c) in cases.iter().enumerate() {
        let r = register(&c.source, &c.target, &cfg, 0).expect("valid clouds");
        // The bar's axis in the target, as the truth and as the estimate
        // carry the source's axis there (up to the bar's end-for-end flip).
        let axis_in_source = c.truth.inverse().rotation * (c.object_in_target.rotation * Vector3::z());
        let (want, got) = (
            c.truth.rotation * axis_in_source,
            r.transform.rotation * axis_in_source,
        );
        let off = want.dot(&got).abs().min(1.0).acos().to_degrees();
        if off > 10.0 {
            lying += &format!(" case{k}: axis {off:.0}° off;");
        }
    }
    let (ok, misses) = run(&cases, &bar_turns(), 5.0, 0.005);
    println!("bar: {ok}/12 within 5°/5 mm;{misses}{lying}");
    assert!(lying.is_empty(), "bar: long axis confused:{lying}");
    // main before the two-way score: 9/12.
    assert!(ok >= 11, "bar: {ok}/12 within 5°/5 mm;{misses}");
}

/// A 2.5 cm cube (about 150 points at 4 mm) with 1.5 mm depth noise along
/// each camera's line of sight, seen by two cameras against three.
#[test]
fn a_small_cube_with_depth_noise_registers_within_five_degrees() {
    let cube = box_mesh([0.0125; 3], [180, 30, 25]);
    // The cube's own frame is its centre, 1.25 cm above the table origin.
    let lift = Pose::translation(0.0, 0.0, 0.0125);
    let cases: Vec<Case> = (0..12)
        .map(|k| {
            let mut c = case(&cube, 400 + k, 2, 0.0015);
            c.object_in_target *= lift;
            c.object_in_source *= lift;
            c
        })
        .collect();
    export("cube", &cases, None, true);
    let (ok, misses) = run(&cases, &cube_turns(), 5.0, 0.005);
    println!("cube: {ok}/12 within 5°/5 mm;{misses}");
    // main before the two-way score: 10/12.
    assert!(ok >= 11, "cube: {ok}/12 within 5°/5 mm;{misses}");
}

/// A plain cylinder with a thin handle of under 5 % of its points: only
/// the handle fixes the turn about the axis, and it must come out right.
#[test]
fn a_mug_whose_handle_is_a_few_percent_of_its_points_keeps_its_yaw() {
    let mut mug = Mesh::default();
    mug.add_cylinder([0.0, 0.0, 0.0], 0.04, 0.1, 40, [190, 40, 40]);
    mug.add_box([0.047, 0.0, 0.05], [0.007, 0.004, 0.022], [190, 40, 40]);
    let cases: Vec<Case> = (0..10).map(|k| case(&mug, 500 + k, 3, 0.001)).collect();
    for c in &cases {
        // The handle's share of the target (points beyond the body's radius).
        let inv = c.object_in_target.inverse();
        let handle = c
            .target
            .points
            .iter()
            .filter(|p| {
                let q = inv * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                q.x.hypot(q.y) > 0.044
            })
            .count();
        assert!(
            handle * 20 <= c.target.len(),
            "handle {handle} of {}",
            c.target.len()
        );
    }
    export("mug", &cases, None, false);
    let (ok, misses) = run(&cases, &[UnitQuaternion::identity()], 5.0, 0.005);
    println!("mug: {ok}/10 within 5°/5 mm;{misses}");
    // main before the two-way score: 1/10 (the yaw that lines the views
    // up, not the handles).
    assert!(ok >= 8, "mug: {ok}/10 within 5°/5 mm;{misses}");
}

/// The same textured object under other light: the source's colours are
/// darker and warmer than the target's. Geometry alone pins the pose;
/// colour must not pull it off.
#[test]
fn changed_lighting_does_not_cost_precision() {
    let drill = shape("drill").expect("known shape");
    let lift = Pose::translation(0.0, 0.0, 0.09);
    let cases: Vec<Case> = (0..10)
        .map(|k| {
            let mut c = case(&drill_on_table(&drill, &lift), 600 + k, 3, 0.001);
            if let Some(colors) = c.source.colors.as_mut() {
                for (i, col) in colors.iter_mut().enumerate() {
                    // A dimmer, warmer light with a gradient across the scene.
                    let g = 0.55 + 0.25 * ((i % 97) as f64 / 97.0);
                    *col = [
                        (col[0] as f64 * g + 30.0).min(255.0) as u8,
                        (col[1] as f64 * g + 10.0).min(255.0) as u8,
                        (col[2] as f64 * g).min(255.0) as u8,
                    ];
                }
            }
            c
        })
        .collect();
    export("lighting", &cases, None, false);
    let (ok, misses) = run(&cases, &[UnitQuaternion::identity()], 1.0, 0.002);
    println!("lighting: {ok}/10 within 1°/2 mm;{misses}");
    // main before colour was gated on the albedo: 6/10.
    assert!(ok >= 8, "lighting: {ok}/10 within 1°/2 mm;{misses}");
}

/// The drill shape moved so that it rests on the table (z ≥ 0).
fn drill_on_table(drill: &Mesh, lift: &Pose) -> Mesh {
    let mut m = Mesh::default();
    m.add_mesh(drill, lift);
    m.texture = drill.texture;
    m
}
