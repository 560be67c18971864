//! Segmented, world-frame point clouds from a recording's frame sets:
//! every camera's depth deprojected with its K and TF pose, split by the
//! instance mask, colored, fused over cameras, cropped and voxelised.
//!
//! Each point also gets a unit vector toward the camera that saw it, stored
//! as the cloud's normals: registration re-estimates normals by PCA and uses
//! these only for their sign, which is what makes FPFH comparable between
//! a demo and a new scene.

use std::collections::BTreeMap;

use mp_library::{PointCloud, voxel_downsample};
use nalgebra::Vector3;

use crate::grid::Grid;
use crate::mcap_file::{McapFile, chunk_messages, linear_messages};
use crate::messages::Nanos;
use crate::perception::{Payload, View, cross_check};
use crate::profile::Profile;
use crate::session::Session;
use crate::temporal;

/// The images of one camera around a time: the colour nearest to it, and
/// every depth and mask image from `WINDOW` before it to
/// [`temporal::SPAN`] after it (the nearest is the reference frame, later
/// ones are fused into it).
struct Shot {
    color: Option<(u64, Payload)>,
    depth: Vec<Payload>,
    mask: Vec<Payload>,
}

/// How many of a shot's depth (or mask) messages after the requested time
/// are kept: the reference frame, the later ones [`temporal`] fuses, and
/// one to spare for pairing masks with depth.
const AFTER_KEPT: usize = temporal::MAX_FRAMES + 1;

/// Keeps one depth or mask message of a shot (made by `payload` only if
/// kept): every one up to the requested time `t` (a window's worth), and
/// of those after it only the earliest [`AFTER_KEPT`], whatever order
/// they are read in, so a 30 Hz camera does not hold a second of full
/// frames per step.
fn admit(list: &mut Vec<Payload>, log_time: Nanos, t: Nanos, payload: impl FnOnce() -> Payload) {
    if log_time <= t {
        list.push(payload());
        return;
    }
    let after = list.iter().filter(|p| p.log_time > t).count();
    if after < AFTER_KEPT {
        list.push(payload());
        return;
    }
    let latest = list
        .iter()
        .enumerate()
        .filter(|(_, p)| p.log_time > t)
        .max_by_key(|(_, p)| p.log_time)
        .map(|(i, _)| i);
    if let Some(i) = latest.filter(|&i| log_time < list[i].log_time) {
        list[i] = payload();
    }
}

/// One frame's depth and mask messages (no mask for a camera without one).
type Frame<'a> = (&'a Payload, Option<&'a Payload>);

impl Shot {
    /// The reference frame (depth and mask nearest to `t`) and up to
    /// [`temporal::MAX_FRAMES`]` - 1` later depth frames, each with the mask
    /// nearest to it in time (within 50 ms). With `masked` false (the
    /// camera records no mask), depth alone.
    fn frames(&self, t: Nanos, masked: bool) -> Option<(Frame<'_>, Vec<Frame<'_>>)> {
        fn nearest(list: &[Payload], at: Nanos) -> Option<&Payload> {
            list.iter().min_by_key(|p| (p.log_time.abs_diff(at), p.log_time))
        }
        let depth = nearest(&self.depth, t).filter(|d| d.log_time.abs_diff(t) <= WINDOW)?;
        let mut later: Vec<&Payload> = self
            .depth
            .iter()
            .filter(|d| d.log_time > depth.log_time && d.log_time <= t + temporal::SPAN)
            .collect();
        later.sort_by_key(|d| d.log_time);
        if !masked {
            let extra = later
                .into_iter()
                .map(|d| (d, None))
                .take(temporal::MAX_FRAMES - 1)
                .collect();
            return Some(((depth, None), extra));
        }
        let mask = nearest(&self.mask, t).filter(|m| m.log_time.abs_diff(t) <= WINDOW)?;
        let extra = later
            .into_iter()
            .filter_map(|d| {
                nearest(&self.mask, d.log_time)
                    .filter(|m| m.log_time.abs_diff(d.log_time) <= 50_000_000 && m.log_time != mask.log_time)
                    .map(|m| (d, Some(m)))
            })
            .take(temporal::MAX_FRAMES - 1)
            .collect();
        Some(((depth, Some(mask)), extra))
    }
}

/// Half-width of the window searched for each camera's images around a
/// requested time: unsynchronised cameras at 5 Hz are at most 0.1 s away.
const WINDOW: Nanos = 150_000_000;

/// Per requested time: instance id → fused, voxelised cloud. Warnings
/// (missing images, size mismatches, unknown encodings) go to `warnings`.
///
/// The front end's stages, in order: the cameras' images decoded and each
/// camera's still frames fused ([`views`]), their relative alignment refined, spilled and flying
/// points removed within and across cameras, the rest fused, cropped,
/// voxelised and pruned to each object's main cluster.
pub fn observe(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    voxel: f64,
    warnings: &mut Vec<String>,
) -> Vec<BTreeMap<u32, PointCloud>> {
    observe_with(session, profile, times, voxel, &FrontEnd::from_env(), warnings)
}

/// The front end's stages that run; all by default.
#[derive(Clone, Debug, PartialEq)]
pub struct FrontEnd {
    pub temporal: bool,
    pub align: bool,
    /// Labelled pixels without depth found again ([`crate::thin`]).
    pub thin: bool,
    /// The cameras slid along the table to where their silhouettes agree
    /// ([`crate::silhouette`]). Off by default: on the foreign stereo rig
    /// it brought the cameras from 4-15 mm of disagreement to 1-6 mm, yet
    /// the policy's score did not rise (docs/benchmarks.md).
    pub slide: bool,
    /// The cameras' colours brought to one exposure and white balance
    /// ([`crate::exposure`]).
    pub exposure: bool,
    pub depth: bool,
    /// The spread band found (stereo cameras) and left out of the cameras'
    /// alignment.
    pub edges: bool,
    /// The spread band dropped from the parts' clouds too: off by default,
    /// since a thin part (a handle) is all band (see `docs/registration.md`).
    pub trim: bool,
    pub cross: bool,
    pub prune: bool,
}

impl Default for FrontEnd {
    fn default() -> Self {
        Self {
            temporal: true,
            align: true,
            thin: true,
            slide: false,
            exposure: true,
            depth: true,
            edges: true,
            trim: false,
            cross: true,
            prune: true,
        }
    }
}

impl FrontEnd {
    pub const NONE: FrontEnd = FrontEnd {
        temporal: false,
        align: false,
        thin: false,
        slide: false,
        exposure: false,
        depth: false,
        edges: false,
        trim: false,
        cross: false,
        prune: false,
    };

    /// All stages, unless the environment variable `MP_FRONT` names the
    /// ones to run ("temporal,align,slide,exposure,thin,depth,edges,trim,cross,prune", or "none"): a diagnostic
    /// switch for measuring what each is worth on a rig.
    pub fn from_env() -> Self {
        let Ok(v) = std::env::var("MP_FRONT") else {
            return Self::default();
        };
        let on = |s: &str| v.split(',').any(|c| c.trim() == s);
        Self {
            temporal: on("temporal"),
            align: on("align"),
            thin: on("thin"),
            slide: on("slide"),
            exposure: on("exposure"),
            depth: on("depth"),
            edges: on("edges"),
            trim: on("trim"),
            cross: on("cross"),
            prune: on("prune"),
        }
    }
}

/// [`observe`] with a chosen set of front-end stages.
pub fn observe_with(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    voxel: f64,
    front: &FrontEnd,
    warnings: &mut Vec<String>,
) -> Vec<BTreeMap<u32, PointCloud>> {
    observed(session, profile, times, voxel, front, warnings, false).0
}

/// How one observation of an unmasked recording was split into instances
/// (`None` for a masked one): the plane, the gripper's points, the
/// instances; or why it could not be.
pub type Split = Option<Result<crate::segment::Segmentation, crate::segment::SegmentError>>;

/// [`observe`], with each observation's [`Split`].
pub fn observe_split(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    voxel: f64,
    warnings: &mut Vec<String>,
) -> (Vec<BTreeMap<u32, PointCloud>>, Vec<Split>) {
    let (clouds, _, splits) = observed(
        session,
        profile,
        times,
        voxel,
        &FrontEnd::from_env(),
        warnings,
        false,
    );
    (clouds, splits)
}

/// [`observe_split`], with every camera's frame of each time kept for a
/// viewer (`mp-ingest --inspect --rerun`).
pub fn observe_split_frames(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    voxel: f64,
    warnings: &mut Vec<String>,
) -> (Vec<Vec<CameraFrame>>, Vec<Split>) {
    let (_, frames, splits) = observed(
        session,
        profile,
        times,
        voxel,
        &FrontEnd::from_env(),
        warnings,
        true,
    );
    (frames, splits)
}

/// What one camera saw at an observation, as a viewer shows it: the
/// images the front end used and the labelled points it removed.
pub struct CameraFrame {
    pub camera: String,
    pub width: usize,
    pub height: usize,
    /// fx, fy, cx, cy.
    pub k: [f64; 4],
    /// World from the camera's optical frame, as recorded.
    pub pose: mp_library::Pose,
    /// Metres (still frames fused); 0 = no reading.
    pub depth: Vec<f32>,
    pub ids: Vec<u32>,
    pub rgb: Option<Vec<[u8; 3]>>,
    /// World points of labelled pixels the front end removed (spilled
    /// labels, flying points, disagreements between cameras), voxelised.
    pub removed: Vec<[f32; 3]>,
}

/// Every frame's pixels labelled by the instance they fell into (`reach`
/// metres from one of its points), 0 elsewhere: a mask-free scene's split
/// drawn back on the images, so that a viewer shows in each camera the
/// instances it shows in the world.
pub fn label_frames(frames: &mut [CameraFrame], instances: &BTreeMap<u32, PointCloud>, reach: f64) {
    let mut points = Vec::new();
    let mut owner = Vec::new();
    for (&id, c) in instances {
        points.extend(crate::grid::points_of(c));
        owner.extend(std::iter::repeat_n(id, c.len()));
    }
    let grid = Grid::new(&points, reach);
    for f in frames {
        let [fx, fy, cx, cy] = f.k;
        for (i, id) in f.ids.iter_mut().enumerate() {
            let z = f.depth.get(i).copied().unwrap_or(0.0) as f64;
            *id = 0;
            if z <= 0.0 || fx == 0.0 || fy == 0.0 {
                continue;
            }
            let (u, v) = ((i % f.width) as f64, (i / f.width) as f64);
            let local = nalgebra::Point3::new((u - cx) / fx * z, (v - cy) / fy * z, z);
            if let Some(j) = grid.nearest(&points, &(f.pose * local)) {
                *id = owner[j];
            }
        }
    }
}

/// [`observe`], with every camera's frame of each time kept for a viewer.
pub fn observe_frames(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    voxel: f64,
    warnings: &mut Vec<String>,
) -> (Vec<BTreeMap<u32, PointCloud>>, Vec<Vec<CameraFrame>>) {
    observe_frames_with(session, profile, times, voxel, &FrontEnd::from_env(), warnings)
}

/// [`observe_frames`] with a chosen set of front-end stages.
pub fn observe_frames_with(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    voxel: f64,
    front: &FrontEnd,
    warnings: &mut Vec<String>,
) -> (Vec<BTreeMap<u32, PointCloud>>, Vec<Vec<CameraFrame>>) {
    let (clouds, frames, _) = observed(session, profile, times, voxel, front, warnings, true);
    (clouds, frames)
}

/// Per time: the clouds by instance, the cameras' frames (when kept) and
/// the split of an unmasked scene.
type Observed = (Vec<BTreeMap<u32, PointCloud>>, Vec<Vec<CameraFrame>>, Vec<Split>);

/// The front end per time; with `keep`, the cameras' frames too (the
/// clouds are the same either way).
fn observed(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    voxel: f64,
    front: &FrontEnd,
    warnings: &mut Vec<String>,
    keep: bool,
) -> Observed {
    let mut frames = Vec::new();
    let geometric = profile.geometric(&session.cameras).unwrap_or(false);
    let openings = if geometric {
        crate::keyframes::opening(session, profile).unwrap_or_default()
    } else {
        Vec::new()
    };
    let mut previous: BTreeMap<u32, PointCloud> = BTreeMap::new();
    let mut splits = Vec::new();
    let mut tilt_warning = None;
    let own_gripper = match (&profile.gripper_mesh, geometric) {
        (Some(path), true) => crate::gripper_mesh::load(path).ok(),
        _ => None,
    };
    let clouds = views_with(session, profile, times, front.temporal, warnings)
        .into_iter()
        .zip(times)
        .map(|(mut views, &t)| {
            let mut table = None;
            if geometric {
                // Masks, where there are any, are not used: one scene,
                // cropped to the table and what stands on it.
                for v in &mut views {
                    v.ids = v
                        .depth
                        .iter()
                        .map(|&z| if z > 0.0 { crate::segment::SCENE } else { 0 })
                        .collect();
                }
                table = crate::segment::crop_views(&mut views);
            }
            let recorded: Vec<mp_library::Pose> = views.iter().map(|v| v.pose).collect();
            let (mut clouds, bands, removed) = fuse_views(&mut views, profile, voxel, front, keep);
            if geometric {
                let scene = clouds.remove(&crate::segment::SCENE).unwrap_or_default();
                let tcp = session.tf.lookup(profile.world(), profile.gripper(), t).ok();
                let opening = openings
                    .iter()
                    .filter(|o| o.1.is_finite())
                    .min_by_key(|(s, _)| s.abs_diff(t))
                    .map_or(0.08, |o| o.1.clamp(0.0, 0.12));
                // A profile's own gripper mesh (at its modelled opening),
                // else the built-in one with its fingers where recorded.
                let model = own_gripper
                    .clone()
                    .unwrap_or_else(|| gripper_with_fingers_at(opening / 2.0 + 0.005));
                let model = match tcp {
                    Some(at) => swept(&model, at, |s| session.tf.lookup(profile.world(), profile.gripper(), s).ok(), t),
                    None => model,
                };
                let split = crate::segment::segment(
                    &scene,
                    tcp.map(|tcp| crate::segment::GripperAt { model: &model, tcp }),
                    voxel,
                    table,
                );
                if let Ok(s) = &split {
                    // Said once per recording: a tilted table is usually
                    // a calibration to check.
                    let tilt = s.plane.tilt_deg();
                    if tilt > crate::segment::TILT_WARN_DEG && tilt_warning.is_none() {
                        tilt_warning = Some(format!(
                            "the supporting plane is tilted {tilt:.1}° from the world's up at t = {:.3} s (the camera extrinsics or the world frame may be off)",
                            session.rel(t)
                        ));
                    }
                    let parts = s
                        .instances
                        .iter()
                        .map(|(id, c)| (*id, if front.prune { prune(c.clone(), voxel) } else { c.clone() }))
                        .filter(|(_, c)| !c.is_empty())
                        .collect();
                    clouds = crate::segment::carry_ids(&previous, parts);
                    previous = clouds.clone();
                }
                splits.push(Some(split));
            } else {
                splits.push(None);
            }
            if let Some(dir) = std::env::var_os("MP_DUMP_CLOUDS") {
                dump(
                    session,
                    &views,
                    &recorded,
                    &bands,
                    front,
                    &clouds,
                    profile,
                    voxel,
                    dump_index(&session.path),
                    dir.as_ref(),
                );
            }
            if let Some(removed) = removed {
                frames.push(
                    views
                        .into_iter()
                        .zip(recorded)
                        .zip(removed)
                        .map(|((v, pose), r)| CameraFrame {
                            k: v.intrinsics(),
                            camera: v.camera,
                            width: v.width,
                            height: v.height,
                            pose,
                            depth: v.depth,
                            ids: v.ids,
                            rgb: v.rgb,
                            removed: voxel_downsample(&PointCloud::from_points(r), voxel).points,
                        })
                        .collect(),
                );
            }
            clouds
        })
        .collect();
    warnings.extend(tilt_warning);
    (clouds, frames, splits)
}

/// What [`fuse_views`] returns: the clouds by instance, each view's spread
/// band, and (when kept) each view's removed labelled points.
pub type Fused = (
    BTreeMap<u32, PointCloud>,
    Vec<Vec<bool>>,
    Option<Vec<Vec<[f32; 3]>>>,
);

/// One observation's decoded views (still frames already fused) through
/// the front end: the spread band, the cameras' alignment, thin parts
/// found again, the labelled points fused by instance, cropped,
/// voxelised and pruned. Returns the clouds by instance, each view's
/// band, and with `keep` each view's removed labelled points. What
/// `observe` runs per time, and what `mp-serve` runs on a request's
/// cameras.
pub fn fuse_views(views: &mut [View], profile: &Profile, voxel: f64, front: &FrontEnd, keep: bool) -> Fused {
    // Depth alone decides the band, so it is found once, before the
    // alignment moves the poses, and serves both stages.
    let spreading: Vec<bool> = views
        .iter()
        .map(|v| v.edge_spread_share() > crate::perception::SPREADING)
        .collect();
    let bands: Vec<Vec<bool>> = if front.edges {
        views
            .iter()
            .zip(&spreading)
            .map(|(v, &s)| v.spread_band_if(s))
            .collect()
    } else {
        Vec::new()
    };
    if front.align {
        crate::alignment::align_with(views, &bands);
    }
    if front.slide {
        crate::silhouette::align(views);
    }
    // On the aligned poses, so that two cameras' readings of one point
    // are compared.
    if front.exposure {
        crate::exposure::balance(views);
    }
    if front.thin {
        crate::thin::recover(views, &spreading);
    }
    let mut removed = keep.then(|| vec![Vec::new(); views.len()]);
    let clouds: BTreeMap<u32, PointCloud> = fuse(views, &bands, front, removed.as_mut(), None)
        .into_iter()
        .map(|(id, c)| {
            let c = voxel_downsample(&crop(c, profile), voxel);
            let whole = id == crate::segment::SCENE || !front.prune;
            (id, if whole { c } else { prune(c, voxel) })
        })
        .filter(|(_, c)| !c.is_empty())
        .collect();
    (clouds, bands, removed)
}

/// How far apart the hand's poses are taken along its path through the
/// fused frames: half the margin within which a point counts as the
/// hand's, so the swept model leaves no gap between two of them.
const SWEEP_STEP: f64 = 0.005;

/// `model` (in the TCP frame at `at`, the pose at `t`) with the hand's
/// palm added wherever `pose_at` puts it over the frames fused for `t` (from
/// [`WINDOW`] before it to [`temporal::SPAN`] after), each pose at least
/// [`SWEEP_STEP`] from the last one kept. The frames fused for a step that
/// starts as the hand leaves the last release show the hand all along its
/// way up; at one pose the rest of it stays in the scene as an instance.
/// A hand that stays put gives `model` as it is.
fn swept(
    model: &PointCloud,
    at: mp_library::Pose,
    pose_at: impl Fn(Nanos) -> Option<mp_library::Pose>,
    t: Nanos,
) -> PointCloud {
    const SAMPLES: u64 = 40;
    let (from, span) = (t.saturating_sub(WINDOW), WINDOW + temporal::SPAN);
    let mut kept = vec![at];
    for k in 0..=SAMPLES {
        let Some(p) = pose_at(from + span / SAMPLES * k) else {
            continue;
        };
        // A point at the palm's far end moves by the turn times its arm
        // (about 0.1 m) as well as by the shift.
        let apart = |q: &mp_library::Pose| {
            let d = q.inverse() * p;
            d.translation.vector.norm() + 0.1 * d.rotation.angle()
        };
        if kept.iter().all(|q| apart(q) >= SWEEP_STEP) {
            kept.push(p);
        }
    }
    if kept.len() == 1 {
        return model.clone();
    }
    let inv = at.inverse();
    // Only the hand behind its fingers (the palm and wrist) is swept: the
    // fingers are what held the part just released, and swept up past it
    // they would take its top.
    let palm: Vec<[f32; 3]> = model
        .points
        .iter()
        .copied()
        .filter(|m| m[2] < -PALM_BEHIND)
        .collect();
    let points: Vec<[f32; 3]> = kept[1..]
        .iter()
        .flat_map(|p| {
            let rel = inv * p;
            palm.iter().map(move |m| {
                let q = rel * nalgebra::Point3::new(m[0] as f64, m[1] as f64, m[2] as f64);
                [q.x as f32, q.y as f32, q.z as f32]
            })
        })
        .collect();
    let mut out = model.clone();
    out.points
        .extend(voxel_downsample(&PointCloud::from_points(points), 0.5 * SWEEP_STEP).points);
    out.normals = None;
    out.colors = None;
    out
}

/// How far behind the TCP (against its approach axis, metres) the hand is
/// palm, not fingers: the built-in palm starts 5.5 cm back from it (a
/// profile's own mesh is cut there too).
const PALM_BEHIND: f32 = 0.055;

/// The mask-free front end on one observation's decoded views (what
/// `observe` runs per time for a recording without masks, at its first
/// step): one scene cropped to the table and what stands on it, fused,
/// the supporting plane and the gripper's own points removed (the
/// profile's gripper mesh, else the built-in one with its fingers at
/// `opening` metres, at `tcp`), and the rest split into instances.
pub fn segment_views(
    views: &mut [View],
    profile: &Profile,
    voxel: f64,
    front: &FrontEnd,
    tcp: Option<mp_library::Pose>,
    opening: f64,
) -> Result<BTreeMap<u32, PointCloud>, crate::segment::SegmentError> {
    for v in views.iter_mut() {
        v.ids = v
            .depth
            .iter()
            .map(|&z| if z > 0.0 { crate::segment::SCENE } else { 0 })
            .collect();
    }
    let table = crate::segment::crop_views(views);
    let (mut clouds, _, _) = fuse_views(views, profile, voxel, front, false);
    let scene = clouds.remove(&crate::segment::SCENE).unwrap_or_default();
    let model = profile
        .gripper_mesh
        .as_ref()
        .and_then(|p| crate::gripper_mesh::load(p).ok())
        .unwrap_or_else(|| gripper_with_fingers_at(opening.clamp(0.0, 0.12) / 2.0 + 0.005));
    let split = crate::segment::segment(
        &scene,
        tcp.map(|tcp| crate::segment::GripperAt { model: &model, tcp }),
        voxel,
        table,
    )?;
    let parts = split
        .instances
        .iter()
        .map(|(id, c)| {
            (
                *id,
                if front.prune {
                    prune(c.clone(), voxel)
                } else {
                    c.clone()
                },
            )
        })
        .filter(|(_, c)| !c.is_empty())
        .collect();
    Ok(crate::segment::carry_ids(&BTreeMap::new(), parts))
}

/// Per requested time: every camera's images nearest to it, decoded, with
/// their poses as recorded, and the depth of the frames after it fused in
/// ([`temporal`]). A camera missing an image or with a broken one is left
/// out, with a warning.
pub fn views(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    warnings: &mut Vec<String>,
) -> Vec<Vec<View>> {
    views_with(session, profile, times, true, warnings)
}

/// [`views`], with the temporal fusion on or off.
pub fn views_with(
    session: &Session,
    profile: &Profile,
    times: &[Nanos],
    temporal: bool,
    warnings: &mut Vec<String>,
) -> Vec<Vec<View>> {
    // Masks a geometric run ignores are not waited for either.
    let geometric = profile.geometric(&session.cameras).unwrap_or(false);
    let mut wanted: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
    for (c, cam) in session.cameras.iter().enumerate() {
        wanted.insert(cam.topics.color.as_str(), (c, 0));
        wanted.insert(cam.topics.depth.as_str(), (c, 1));
        if let Some(mask) = cam.topics.mask.as_ref().filter(|_| !geometric) {
            wanted.insert(mask.as_str(), (c, 2));
        }
    }
    let mut shots: Vec<Vec<Shot>> = times
        .iter()
        .map(|_| {
            session
                .cameras
                .iter()
                .map(|_| Shot {
                    color: None,
                    depth: Vec::new(),
                    mask: Vec::new(),
                })
                .collect()
        })
        .collect();
    for file in &session.files {
        let Ok(map) = McapFile::open(file, session.read_limit) else {
            continue;
        };
        let mut take = |msg: &mcap::Message| {
            let Some(&(c, kind)) = wanted.get(msg.channel.topic.as_str()) else {
                return;
            };
            for (k, &t) in times.iter().enumerate() {
                let span = if kind == 0 { WINDOW } else { temporal::SPAN };
                if msg.log_time + WINDOW < t || msg.log_time > t + span {
                    continue;
                }
                let shot = &mut shots[k][c];
                match kind {
                    0 => {
                        let d = msg.log_time.abs_diff(t);
                        if shot.color.as_ref().is_none_or(|s| d < s.0) {
                            shot.color = Some((d, Payload::of(msg)));
                        }
                    }
                    1 => admit(&mut shot.depth, msg.log_time, t, || Payload::of(msg)),
                    _ => admit(&mut shot.mask, msg.log_time, t, || Payload::of(msg)),
                }
            }
        };
        // With a summary, only the chunks whose time range meets a wanted
        // frame are decompressed (a handful, not the whole recording);
        // without one (a recording cut off by a crash), a linear scan.
        let summary = map.summary().filter(|s| !s.chunk_indexes.is_empty());
        if let Some(summary) = summary {
            for ci in &summary.chunk_indexes {
                let near = times.iter().any(|&t| {
                    ci.message_start_time <= t + temporal::SPAN && ci.message_end_time + WINDOW >= t
                });
                if !near {
                    continue;
                }
                // A damaged chunk loses its frames; the warning about a
                // missing image names the camera and time.
                let _ = chunk_messages(&map, &summary, ci, &mut take);
            }
            continue;
        }
        // The first pass warned about where the scan stopped.
        let _ = linear_messages(&map, &mut take);
    }
    // Colour that did not decode: per camera and topic, how many frame
    // sets lost it and the first reason, told once below.
    let mut no_color: BTreeMap<(String, String), (usize, String)> = BTreeMap::new();
    let mut frame_sets: BTreeMap<String, usize> = BTreeMap::new();
    let out = times
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            let mut views = Vec::new();
            for (c, cam) in session.cameras.iter().enumerate() {
                let shot = &shots[k][c];
                let Some(((depth, mask), later)) = shot.frames(t, cam.topics.mask.is_some() && !geometric)
                else {
                    warnings.push(format!(
                        "camera '{}': no depth or mask image within 0.15 s of t = {:.3} s",
                        cam.name,
                        session.rel(t)
                    ));
                    continue;
                };
                match View::decode(
                    session,
                    profile,
                    cam,
                    depth,
                    mask,
                    shot.color.as_ref().map(|c| &c.1),
                ) {
                    Ok(mut view) => {
                        if temporal {
                            // A later frame that does not decode only
                            // leaves the median one frame shorter.
                            let others: Vec<View> = later
                                .iter()
                                .filter_map(|(d, m)| View::decode(session, profile, cam, d, *m, None).ok())
                                .collect();
                            temporal::fuse(&mut view, &others);
                        }
                        if shot.color.is_some() {
                            *frame_sets.entry(cam.name.clone()).or_default() += 1;
                        }
                        if let Some((topic, why)) = &view.color_error {
                            let e = no_color
                                .entry((cam.name.clone(), topic.clone()))
                                .or_insert((0, why.split_whitespace().collect::<Vec<_>>().join(" ")));
                            e.0 += 1;
                        }
                        views.push(view)
                    }
                    Err(w) => warnings.push(format!(
                        "camera '{}' at t = {:.3} s: {w}",
                        cam.name,
                        session.rel(t)
                    )),
                }
            }
            views
        })
        .collect();
    for ((camera, topic), (n, why)) in no_color {
        let of = frame_sets.get(&camera).copied().unwrap_or(n);
        warnings.push(format!(
            "camera '{camera}': {topic}: colour did not decode in {n} of {of} frame sets ({why}); \
             those points carry no colour"
        ));
    }
    out
}

/// Every camera's trusted labelled points, by instance id, with colors and
/// a unit vector toward the camera that saw each.
/// `bands[k]` flags view `k`'s spread edges (none where it is short).
/// With `removed`, each view's labelled points that were dropped go there.
/// With `only`, just that view's points (checked against all views).
fn fuse(
    views: &[View],
    bands: &[Vec<bool>],
    front: &FrontEnd,
    mut removed: Option<&mut Vec<Vec<[f32; 3]>>>,
    only: Option<usize>,
) -> BTreeMap<u32, PointCloud> {
    let mut parts: BTreeMap<u32, PointCloud> = BTreeMap::new();
    for (a, view) in views.iter().enumerate() {
        if only.is_some_and(|o| o != a) {
            continue;
        }
        let n = view.width * view.height;
        let depth_bad = if front.depth {
            view.depth_outliers()
        } else {
            vec![false; n]
        };
        let edge_bad = |i: usize| front.trim && bands.get(a).and_then(|b| b.get(i)) == Some(&true);
        let cross_bad = if front.cross {
            cross_check(views, a)
        } else {
            vec![false; n]
        };
        let origin = view.pose.translation.vector;
        for i in 0..n {
            let id = view.ids[i];
            if id == 0 {
                continue;
            }
            if depth_bad[i] || edge_bad(i) || cross_bad[i] {
                if let (Some(r), Some(p)) = (removed.as_deref_mut(), view.point(i)) {
                    r[a].push([p.x as f32, p.y as f32, p.z as f32]);
                }
                continue;
            }
            let Some(pw) = view.point(i) else { continue };
            let toward: Vector3<f64> = (origin - pw.coords).normalize();
            let part = parts.entry(id).or_insert_with(|| PointCloud {
                points: Vec::new(),
                colors: Some(Vec::new()),
                normals: Some(Vec::new()),
            });
            part.points.push([pw.x as f32, pw.y as f32, pw.z as f32]);
            if let Some(nm) = part.normals.as_mut() {
                nm.push([toward.x as f32, toward.y as f32, toward.z as f32]);
            }
            match (view.rgb.as_ref().and_then(|c| c.get(i)), part.colors.as_mut()) {
                (Some(c), Some(cs)) => cs.push(*c),
                _ => part.colors = None,
            }
        }
    }
    parts
}

/// The next observation number of `path`'s dumps in this process: a
/// recording's observations are asked for in more than one call (a
/// mask-free demo's view after its last release comes after its steps'),
/// and each needs its own files.
fn dump_index(path: &std::path::Path) -> usize {
    static SEEN: std::sync::Mutex<BTreeMap<std::path::PathBuf, usize>> =
        std::sync::Mutex::new(BTreeMap::new());
    let mut seen = SEEN.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let k = seen.entry(path.to_path_buf()).or_insert(0);
    *k += 1;
    *k - 1
}

/// The diagnostic `MP_DUMP_CLOUDS=DIR`: each observation's fused clouds,
/// and each camera's share of them, as PLY files named
/// `<recording>-o<observation>-id<instance>-<camera or all>.ply`, so that
/// a rig's clouds can be compared with a ground truth outside the project.
#[allow(clippy::too_many_arguments)]
fn dump(
    session: &Session,
    views: &[View],
    recorded: &[mp_library::Pose],
    bands: &[Vec<bool>],
    front: &FrontEnd,
    clouds: &BTreeMap<u32, PointCloud>,
    profile: &Profile,
    voxel: f64,
    k: usize,
    dir: &std::path::Path,
) {
    let name = |p: Option<&std::ffi::OsStr>| p.map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let parent = session.path.parent().and_then(|p| p.file_name());
    let stem = format!("{}_{}", name(parent), name(session.path.file_stem()));
    let _ = std::fs::create_dir_all(dir);
    let write = |id: u32, who: &str, c: &PointCloud| {
        let path = dir.join(format!("{stem}-o{k}-id{id}-{who}.ply"));
        if let Err(e) = mp_library::ply::write_ply_format(&path, c, true) {
            eprintln!("MP_DUMP_CLOUDS: {}: {e}", path.display());
        }
    };
    for (id, c) in clouds {
        write(*id, "all", c);
    }
    // Each camera's pose as recorded and as the front end used it (row-major 4x4s).
    let matrix = |p: &mp_library::Pose| {
        let m = p.to_homogeneous();
        (0..16)
            .map(|k| format!("{}", m[(k / 4, k % 4)]))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let poses: String = views
        .iter()
        .zip(recorded)
        .map(|(v, r)| format!("{} {} {}\n", v.camera, matrix(r), matrix(&v.pose)))
        .collect();
    let _ = std::fs::write(dir.join(format!("{stem}-o{k}-poses.txt")), poses);
    // The unlabelled scene (the table, mostly), as instance 0.
    let background: Vec<[f32; 3]> = views
        .iter()
        .flat_map(|v| {
            (0..v.depth.len())
                .step_by(3)
                .filter(|&i| v.ids[i] == 0)
                .filter_map(|i| v.point(i))
                .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        })
        .collect();
    write(
        0,
        "all",
        &voxel_downsample(&crop(PointCloud::from_points(background), profile), voxel),
    );
    for (a, view) in views.iter().enumerate() {
        for (id, c) in fuse(views, bands, front, None, Some(a)) {
            let c = voxel_downsample(&crop(c, profile), voxel);
            if !c.is_empty() {
                write(id, &view.camera, &c);
            }
        }
    }
}

/// Keeps an object's main cluster: the largest set of voxels linked within
/// 2.5 voxels, and any other set at least a fifth its size (a part seen
/// apart, such as a handle across a gap); drops stray specks.
fn prune(c: PointCloud, voxel: f64) -> PointCloud {
    if c.len() < 10 {
        return c;
    }
    let points = crate::grid::points_of(&c);
    let grid = Grid::new(&points, 2.5 * voxel);
    let mut label = vec![usize::MAX; c.len()];
    let mut sizes = Vec::new();
    for seed in 0..c.len() {
        if label[seed] != usize::MAX {
            continue;
        }
        let comp = sizes.len();
        let mut stack = vec![seed];
        label[seed] = comp;
        let mut size = 0;
        while let Some(i) = stack.pop() {
            size += 1;
            for j in grid.within(&points, &points[i]) {
                if label[j] == usize::MAX {
                    label[j] = comp;
                    stack.push(j);
                }
            }
        }
        sizes.push(size);
    }
    let largest = sizes.iter().copied().max().unwrap_or(0);
    let keep: Vec<usize> = (0..c.len()).filter(|&i| 5 * sizes[label[i]] >= largest).collect();
    c.select(&keep)
}

fn crop(c: PointCloud, profile: &Profile) -> PointCloud {
    let Some(ws) = &profile.workspace else { return c };
    let keep: Vec<usize> = (0..c.len())
        .filter(|&i| {
            let p = c.points[i];
            (0..3).all(|k| p[k] as f64 >= ws.min[k] && p[k] as f64 <= ws.max[k])
        })
        .collect();
    c.select(&keep)
}

/// The built-in gripper as a cloud in its TCP frame (z: approach, y: the
/// fingers' closing direction): a palm and two open fingers, 2 mm apart.
pub fn gripper_model() -> PointCloud {
    gripper_with_fingers_at(0.045)
}

/// The built-in gripper with its fingers' centres `y` from the TCP (the
/// model's own 0.045 is open 80 mm).
pub fn gripper_with_fingers_at(y: f64) -> PointCloud {
    let mut pts = Vec::new();
    let mut boxes = vec![([0.0, 0.0, -0.075], [0.012, 0.055, 0.02])];
    for s in [-1.0, 1.0] {
        boxes.push(([0.0, s * y, -0.03], [0.009, 0.005, 0.027]));
    }
    let step = 0.002;
    for (c, h) in boxes {
        let n: Vec<usize> = h.iter().map(|x: &f64| (2.0 * x / step).ceil() as usize).collect();
        for i in 0..=n[0] {
            for j in 0..=n[1] {
                for k in 0..=n[2] {
                    let on_face = i == 0 || j == 0 || k == 0 || i == n[0] || j == n[1] || k == n[2];
                    if !on_face {
                        continue;
                    }
                    let p = [
                        c[0] - h[0] + 2.0 * h[0] * i as f64 / n[0] as f64,
                        c[1] - h[1] + 2.0 * h[1] * j as f64 / n[1] as f64,
                        c[2] - h[2] + 2.0 * h[2] * k as f64 / n[2] as f64,
                    ];
                    pts.push([p[0] as f32, p[1] as f32, p[2] as f32]);
                }
            }
        }
    }
    let mut c = PointCloud::from_points(pts);
    c.colors = Some(vec![[80, 80, 85]; c.len()]);
    c
}

/// Smallest distance between any point of `a` and any point of `b`.
pub fn cloud_distance(a: &PointCloud, b: &PointCloud) -> f64 {
    let mut best = f64::INFINITY;
    for p in &a.points {
        for q in &b.points {
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            best = best.min(d as f64);
        }
    }
    best.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hand moving 6 cm through the second of frames fused for a step
    /// is removed all along its way, palm first: the model swept over
    /// its poses reaches the palm's place 3 and 6 cm on, while the
    /// fingers, which held the part just released, stay where they were
    /// at the step's time. One that stays put is its model, to the bit.
    #[test]
    fn a_hand_moving_through_the_fused_frames_is_swept() {
        let model = gripper_with_fingers_at(0.04);
        let t: Nanos = 2_000_000_000;
        let at = mp_library::Pose::translation(0.1, 0.0, 0.3);
        assert_eq!(swept(&model, at, |_| Some(at), t).points, model.points);
        let moving = |s: Nanos| {
            let f = ((s as f64 - t as f64) / 1e9).clamp(0.0, 1.0);
            Some(mp_library::Pose::translation(0.1 + 0.06 * f, 0.0, 0.3))
        };
        let sweep = swept(&model, at, moving, t);
        let near = |c: &PointCloud, q: [f32; 3]| {
            c.points
                .iter()
                .any(|p| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>() < 0.004f32.powi(2))
        };
        let by = |p: [f32; 3], dx: f32| [p[0] + dx, p[1], p[2]];
        let back = model
            .points
            .iter()
            .copied()
            .fold([0.0, 0.0, f32::INFINITY], |a, p| if p[2] < a[2] { p } else { a });
        let tip =
            model.points.iter().copied().fold(
                [0.0, 0.0, f32::NEG_INFINITY],
                |a, p| if p[2] > a[2] { p } else { a },
            );
        for dx in [0.03, 0.06] {
            assert!(
                near(&sweep, by(back, dx)) && !near(&model, by(back, dx)),
                "palm {dx}"
            );
        }
        assert!(!near(&sweep, by(tip, 0.06)), "a fingertip swept");
    }

    #[test]
    fn a_recordings_dumps_are_numbered_across_calls() {
        let (a, b) = (
            std::path::Path::new("/nowhere/dump-index-a.mcap"),
            std::path::Path::new("/nowhere/dump-index-b.mcap"),
        );
        assert_eq!((dump_index(a), dump_index(a)), (0, 1));
        assert_eq!(dump_index(b), 0);
        assert_eq!(dump_index(a), 2);
    }

    #[test]
    fn a_fast_camera_keeps_the_earliest_frames_after_the_time() {
        let at = |ns: Nanos| Payload {
            log_time: ns,
            ..Payload::default()
        };
        let t = 1_000;
        let mut list = Vec::new();
        // Read out of order: 30 frames after t, 3 before it.
        let mut times: Vec<Nanos> = (1..=30).map(|k| t + 7 * ((k * 13) % 31)).collect();
        times.extend([t - 20, t - 10, t]);
        for &ns in &times {
            admit(&mut list, ns, t, || at(ns));
        }
        let mut kept: Vec<Nanos> = list.iter().map(|p| p.log_time).collect();
        kept.sort_unstable();
        let mut want: Vec<Nanos> = times.iter().copied().filter(|&x| x > t).collect();
        want.sort_unstable();
        want.truncate(AFTER_KEPT);
        let mut expected = vec![t - 20, t - 10, t];
        expected.extend(want);
        assert_eq!(kept, expected);
    }
}
