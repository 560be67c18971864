//! The perception front end: one frame set's depth, mask and colour images
//! turned into segmented world points that can be trusted.
//!
//! Real rigs record three defects that a registration cannot undo: learned
//! segmenters spill labels a pixel or two past an object's edge (onto the
//! table far behind it, or onto a neighbour), depth cameras return "flying"
//! points in the gap at silhouettes, and every camera's extrinsics are a
//! little off. Spilled and flying points are removed here, by two checks:
//!
//! 1. [`View::depth_outliers`]: within one image, a labelled pixel lying
//!    well behind another pixel of the same label nearby, or well in front
//!    of its neighbours of that label, is not on that object's surface.
//! 2. [`cross_check`]: a point one camera labels X is looked up in the other
//!    cameras. If another camera sees through it (free space where the point
//!    would be), or sees the same surface there but not as X, it is voted
//!    out; a point no other camera can check is kept.
//!
//! Both tolerate a few pixels of extrinsic error, so that a miscalibrated
//! rig loses its bad points rather than its objects' edges.

use mp_library::Pose;
use nalgebra::Point3;

use crate::images::{self, ImageMsg};
use crate::messages::Nanos;
use crate::profile::Profile;
use crate::session::{CameraStreams, Session};

/// One image message as it was recorded, with what its channel says of it.
#[derive(Clone, Debug, Default)]
pub struct Payload {
    pub schema: String,
    pub encoding: String,
    /// The channel's schema, kept for Foxglove protobuf (its descriptors).
    pub schema_data: Vec<u8>,
    pub log_time: Nanos,
    pub data: Vec<u8>,
}

impl Payload {
    pub fn of(m: &mcap::Message<'_>) -> Self {
        let (schema, schema_data) = m
            .channel
            .schema
            .as_ref()
            .map_or((String::new(), Vec::new()), |s| {
                let data = if crate::foxglove::is_foxglove(&s.name) {
                    s.data.to_vec()
                } else {
                    Vec::new()
                };
                (s.name.clone(), data)
            });
        Self {
            schema,
            encoding: m.channel.message_encoding.clone(),
            schema_data,
            log_time: m.log_time,
            data: m.data.to_vec(),
        }
    }

    pub fn parse(&self) -> Result<ImageMsg<'_>, String> {
        images::parse(&self.schema, &self.encoding, &self.schema_data, &self.data)
    }
}

/// One camera's images at one time, decoded and checked.
pub struct View {
    /// The camera's name (its topic namespace).
    pub camera: String,
    pub width: usize,
    pub height: usize,
    /// fx, fy, cx, cy.
    k: [f64; 4],
    /// World from the camera's optical frame, as recorded.
    pub pose: Pose,
    /// Metres along the optical axis; 0 = no reading.
    pub depth: Vec<f32>,
    /// Instance id per pixel; 0 = background.
    pub ids: Vec<u32>,
    pub rgb: Option<Vec<[u8; 3]>>,
    /// Why a colour image that was there was left out (its topic and the
    /// decoder's reason, or its size): the points then carry no colour,
    /// which a user must hear of (`clouds::views` warns once per camera).
    pub color_error: Option<(String, String)>,
}

/// Same-surface tolerance along a ray, metres: depth noise (a few mm at a
/// metre) plus the misprojection of a few tenths of a degree of extrinsic
/// error, well below the jumps at silhouettes (centimetres).
const SURFACE: f32 = 0.012;
/// Half-width of the windows searched, pixels: a bleed of up to two pixels,
/// the same slack for another camera's misprojection, and as far as a
/// stereo camera spreads a nearer surface over the farther.
const REACH: i64 = 2;

impl View {
    /// A view from arrays already decoded (`mp-serve`'s camera requests):
    /// depth in metres (0 = no reading), instance ids and colours row by
    /// row, intrinsics fx, fy, cx, cy. Sizes must agree with
    /// `width × height`, and the intrinsics be finite with positive focal
    /// lengths.
    #[allow(clippy::too_many_arguments)]
    pub fn from_parts(
        camera: String,
        width: usize,
        height: usize,
        k: [f64; 4],
        pose: Pose,
        depth: Vec<f32>,
        ids: Vec<u32>,
        rgb: Option<Vec<[u8; 3]>>,
    ) -> Result<View, String> {
        let n = width.checked_mul(height).ok_or("the image size overflows")?;
        if depth.len() != n || ids.len() != n || rgb.as_ref().is_some_and(|c| c.len() != n) {
            return Err(format!(
                "camera {camera}: depth, mask and colour must all be {width}x{height}"
            ));
        }
        if !k.iter().all(|x| x.is_finite()) || k[0] <= 0.0 || k[1] <= 0.0 {
            return Err(format!("camera {camera}: intrinsics {k:?} are not a camera's"));
        }
        Ok(View {
            camera,
            width,
            height,
            k,
            pose,
            depth,
            ids,
            rgb,
            color_error: None,
        })
    }

    /// Decodes one camera's depth, mask and (optional) colour messages,
    /// raw or compressed, ROS 2 or Foxglove; colour that does not decode
    /// or has another size is left out, a mask of another size is an error.
    pub fn decode(
        session: &Session,
        profile: &Profile,
        cam: &CameraStreams,
        depth_msg: &Payload,
        mask_msg: Option<&Payload>,
        color_msg: Option<&Payload>,
    ) -> Result<View, String> {
        let info = cam.info.as_ref().ok_or("no CameraInfo")?;
        fn named(topic: &str) -> impl Fn(String) -> String + '_ {
            move |e| format!("{topic}: {e}")
        }
        let depth_img = depth_msg.parse().map_err(named(&cam.topics.depth))?;
        let mut depth = images::depth(&depth_img, profile.depth_scale()).map_err(named(&cam.topics.depth))?;
        let stamp = if depth_img.stamp == 0 {
            depth_msg.log_time
        } else {
            depth_img.stamp
        };
        let mut frame = if depth_img.frame_id.is_empty() {
            info.frame_id.clone()
        } else {
            depth_img.frame_id.clone()
        };
        if let (Some(t), None) = (&cam.topics.depth_info, &cam.depth_info) {
            return Err(format!(
                "{}: depth in its own camera's frame, and no CameraInfo on {t} to register it to the colour by",
                cam.topics.depth
            ));
        }
        if let Some(di) = &cam.depth_info {
            // Depth in the depth camera's own frame: registered to the
            // colour camera, whose pixels the masks and colour share.
            let from = if depth_img.frame_id.is_empty() {
                di.frame_id.clone()
            } else {
                depth_img.frame_id.clone()
            };
            let colour_to_depth = session
                .tf
                .lookup(&info.frame_id, &from, stamp)
                .map_err(|e| format!("{}: registering depth to colour: {e}", cam.topics.depth))?;
            depth = crate::register::to_colour(&depth, di, info, &colour_to_depth)
                .map_err(named(&cam.topics.depth))?;
            frame = info.frame_id.clone();
        }
        let (w, h) = (depth.width, depth.height);
        let ids = match (mask_msg, &cam.topics.mask) {
            (Some(msg), Some(topic)) => {
                let mask = images::ids(&msg.parse().map_err(named(topic))?).map_err(named(topic))?;
                if mask.width != w || mask.height != h {
                    return Err(format!(
                        "mask {}x{} does not match depth {w}x{h}; camera skipped",
                        mask.width, mask.height
                    ));
                }
                mask.pixels
            }
            // No mask: every reading is one unlabelled scene, split later
            // from geometry and colour (crate::segment).
            _ => depth
                .pixels
                .iter()
                .map(|&z| if z > 0.0 { crate::segment::SCENE } else { 0 })
                .collect(),
        };
        let pose = session
            .tf
            .lookup(profile.world(), &frame, stamp)
            .map_err(|e| e.to_string())?;
        let color = color_msg.map(|c| {
            c.parse().and_then(|m| images::rgb(&m)).and_then(|c| {
                if c.width == w && c.height == h {
                    Ok(c.pixels)
                } else {
                    Err(format!(
                        "colour {}x{} does not match depth {w}x{h}",
                        c.width, c.height
                    ))
                }
            })
        });
        let color_topic = cam.topics.color.clone();
        let (rgb, color_error) = match color {
            Some(Ok(px)) => (Some(px), None),
            Some(Err(e)) => (None, Some((color_topic, e))),
            None => (None, None),
        };
        let z = depth.pixels;
        Ok(View {
            camera: cam.name.clone(),
            width: w,
            height: h,
            k: [info.k[0], info.k[4], info.k[2], info.k[5]],
            pose,
            depth: z,
            ids,
            rgb,
            color_error,
        })
    }

    /// fx, fy, cx, cy.
    pub fn intrinsics(&self) -> [f64; 4] {
        self.k
    }

    /// The point seen at pixel `i` in the camera's optical frame, if it
    /// has a reading.
    pub fn local_point(&self, i: usize) -> Option<Point3<f64>> {
        let z = *self.depth.get(i)? as f64;
        if z <= 0.0 {
            return None;
        }
        Some(self.ray_point((i % self.width) as f64, (i / self.width) as f64, z))
    }

    /// The point at depth `z` on the ray through pixel (u, v), in the
    /// optical frame.
    pub(crate) fn ray_point(&self, u: f64, v: f64, z: f64) -> Point3<f64> {
        let [fx, fy, cx, cy] = self.k;
        Point3::new((u - cx) / fx * z, (v - cy) / fy * z, z)
    }

    /// The world point seen at pixel `i`, if it has a reading.
    pub fn point(&self, i: usize) -> Option<Point3<f64>> {
        self.local_point(i).map(|p| self.pose * p)
    }

    /// Pixel column, row and depth of a world point, if it is in view.
    pub(crate) fn project(&self, p: &Point3<f64>) -> Option<(i64, i64, f32)> {
        let (u, v, z) = self.project_subpixel(p)?;
        let (u, v) = (u.round(), v.round());
        let inside = u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64;
        inside.then_some((u as i64, v as i64, z as f32))
    }

    /// Sub-pixel column, row and depth of a world point in front of the
    /// camera, in view or not.
    pub(crate) fn project_subpixel(&self, p: &Point3<f64>) -> Option<(f64, f64, f64)> {
        let c = self.pose.inverse_transform_point(p);
        if c.z <= 1e-3 {
            return None;
        }
        let [fx, fy, cx, cy] = self.k;
        Some((fx * c.x / c.z + cx, fy * c.y / c.z + cy, c.z))
    }

    /// Pixels of the window of half-width `REACH` around (u, v).
    fn window(&self, u: i64, v: i64) -> impl Iterator<Item = usize> + '_ {
        self.window_of(u, v, REACH)
    }

    /// Pixels of the window of half-width `r` around (u, v), row by row.
    pub(crate) fn window_of(&self, u: i64, v: i64, r: i64) -> impl Iterator<Item = usize> + '_ {
        let (w, h) = (self.width as i64, self.height as i64);
        (-r..=r).flat_map(move |dv| {
            (-r..=r).filter_map(move |du| {
                let (uu, vv) = (u + du, v + dv);
                (uu >= 0 && vv >= 0 && uu < w && vv < h).then_some((vv * w + uu) as usize)
            })
        })
    }

    /// Labelled pixels whose depth does not belong to their label's surface
    /// nearby: behind another pixel of that label by more than a silhouette
    /// jump (a label spilled onto what lies behind the object), or in front
    /// of most of them (a flying point in the gap before the object).
    pub fn depth_outliers(&self) -> Vec<bool> {
        let n = self.width * self.height;
        let mut out = vec![false; n];
        let mut same: Vec<f32> = Vec::with_capacity(25);
        for (i, flag) in out.iter_mut().enumerate() {
            let (id, z) = (self.ids[i], self.depth[i]);
            if id == 0 || z <= 0.0 {
                continue;
            }
            same.clear();
            let (u, v) = ((i % self.width) as i64, (i / self.width) as i64);
            same.extend(
                self.window(u, v)
                    .filter(|&j| j != i && self.ids[j] == id && self.depth[j] > 0.0)
                    .map(|j| self.depth[j]),
            );
            if same.is_empty() {
                continue;
            }
            let jump = 2.0 * SURFACE;
            let nearest = same.iter().copied().fold(f32::INFINITY, f32::min);
            let in_front = same.iter().filter(|&&d| d > z + jump).count();
            *flag = z > nearest + jump || 2 * in_front > same.len();
        }
        out
    }
}

/// A camera spreads edges when more than this share of the pixels just
/// outside its masks carries the part's depth ([`View::edge_spread_share`]):
/// ray-cast and time-of-flight depth measure under a tenth there, stereo
/// depth more than half, with masks that bleed too.
pub const SPREADING: f64 = 0.3;

/// A band pixel is a body's rim when at least this many pixels of its
/// label outside the band lie within [`BODY_REACH`] pixels of it.
const BODY: usize = 4;
const BODY_REACH: i64 = 3;

impl View {
    /// Of the pixels just outside a part's mask (another label there, and
    /// two pixels further out a reading more than a silhouette jump behind
    /// the part), the share that carries the part's depth: about none for a
    /// camera that measures each pixel on its own, most for one that
    /// spreads the nearer surface over the farther (stereo).
    pub fn edge_spread_share(&self) -> f64 {
        let (w, h) = (self.width as i64, self.height as i64);
        let jump = 2.0 * SURFACE;
        let (mut spread, mut seen) = (0usize, 0usize);
        for v in 0..h {
            for u in 0..w {
                let i = (v * w + u) as usize;
                let (zi, idi) = (self.depth[i], self.ids[i]);
                if zi <= 0.0 {
                    continue;
                }
                for (du, dv) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
                    let (ju, jv, ku, kv) = (u - du, v - dv, u + 2 * du, v + 2 * dv);
                    if ju < 0 || jv < 0 || ju >= w || jv >= h || ku < 0 || kv < 0 || ku >= w || kv >= h {
                        continue;
                    }
                    let (j, k) = ((jv * w + ju) as usize, (kv * w + ku) as usize);
                    let (idj, zj, zk) = (self.ids[j], self.depth[j], self.depth[k]);
                    if idj == 0 || idj == idi || zj <= 0.0 || self.ids[k] != idi || zk <= zj + jump {
                        continue;
                    }
                    seen += 1;
                    if (zi - zj).abs() <= SURFACE {
                        spread += 1;
                    }
                }
            }
        }
        spread as f64 / seen.max(1) as f64
    }

    /// [`View::silhouette_band`] if this camera spreads edges
    /// ([`SPREADING`]), else nothing flagged: a camera that measures each
    /// pixel on its own keeps its parts' true edges.
    pub fn spread_band(&self) -> Vec<bool> {
        self.spread_band_if(self.edge_spread_share() > SPREADING)
    }

    /// [`View::spread_band`] for a camera already known to spread edges
    /// (`spreading`) or not, so the share is measured once.
    pub fn spread_band_if(&self, spreading: bool) -> Vec<bool> {
        if spreading {
            self.keep_thin(self.silhouette_band())
        } else {
            vec![false; self.width * self.height]
        }
    }

    /// `band` without its pixels that have under [`BODY`] pixels of their
    /// label outside the band within [`BODY_REACH`] pixels: a structure
    /// a few pixels wide (a mug's handle, a hook) is all band, and
    /// peeling it would remove it, where on a body the band is its rim.
    fn keep_thin(&self, band: Vec<bool>) -> Vec<bool> {
        let w = self.width as i64;
        let mut out = band.clone();
        for (i, flag) in out.iter_mut().enumerate() {
            let id = self.ids[i];
            if !*flag || id == 0 {
                continue;
            }
            let body = self
                .window_of(i as i64 % w, i as i64 / w, BODY_REACH)
                .filter(|&j| !band[j] && self.ids[j] == id && self.depth[j] > 0.0)
                .count();
            *flag = body >= BODY;
        }
        out
    }

    /// Pixels within [`REACH`] (2) pixels of a reading more than a
    /// silhouette jump farther: the band where a stereo camera spreads a
    /// nearer surface over what lies behind it. A mask from colour that
    /// bleeds outward meets that depth there, so neither check above can
    /// tell the band from the part; it is dropped from the parts' clouds
    /// (what it covers of a part's true edge another camera sees face on)
    /// and from the cameras' alignment, whose sides it would move outward.
    /// Holes do not count as farther: a texture-less patch says nothing of
    /// the depth behind.
    pub fn silhouette_band(&self) -> Vec<bool> {
        let mut out = vec![false; self.width * self.height];
        let jump = 2.0 * SURFACE;
        for (i, flag) in out.iter_mut().enumerate() {
            let z = self.depth[i];
            if z <= 0.0 {
                continue;
            }
            let (u, v) = ((i % self.width) as i64, (i / self.width) as i64);
            *flag = self.window(u, v).any(|j| self.depth[j] > z + jump);
        }
        out
    }
}

/// For each labelled pixel of `views[a]`: is it contradicted by the other
/// cameras? Votes against: another camera sees farther than the point all
/// around where it projects (free space), or sees the same surface there
/// with no pixel of the point's label nearby. Votes for: it sees the same
/// surface with that label. A point is contradicted when the votes against
/// outnumber those for.
pub fn cross_check(views: &[View], a: usize) -> Vec<bool> {
    let view = &views[a];
    let mut out = vec![false; view.width * view.height];
    for (i, flag) in out.iter_mut().enumerate() {
        let id = view.ids[i];
        if id == 0 {
            continue;
        }
        let Some(p) = view.point(i) else { continue };
        let (mut against, mut support) = (0, 0);
        for (b, other) in views.iter().enumerate() {
            if b == a {
                continue;
            }
            let Some((u, v, zp)) = other.project(&p) else {
                continue;
            };
            let mut seen = false;
            let mut nearest = f32::INFINITY;
            let mut labelled = false;
            for j in other.window(u, v) {
                let z = other.depth[j];
                if z <= 0.0 {
                    continue;
                }
                seen = true;
                nearest = nearest.min(z);
                labelled |= other.ids[j] == id && (z - zp).abs() <= SURFACE;
            }
            if !seen {
                continue;
            }
            if labelled {
                support += 1;
            } else if nearest > zp + SURFACE {
                against += 1; // the other camera sees through the point
            } else if (nearest - zp).abs() <= SURFACE {
                against += 1; // the same surface, labelled otherwise
            }
            // else: occluded in the other camera, no vote.
        }
        *flag = against > support;
    }
    out
}

/// A ray-cast scene for the front end's tests: a table and a cube seen by
/// three cameras.
#[cfg(test)]
pub(crate) mod fixtures {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// A camera at `origin` looking at the world origin, z up.
    pub(crate) fn view(origin: [f64; 3], render: impl Fn(&Point3<f64>, &Vector3<f64>) -> (f32, u32)) -> View {
        let (w, h) = (128, 96);
        let eye = Point3::from(origin);
        let fwd = (Point3::origin() - eye).normalize();
        let right = fwd.cross(&Vector3::z()).normalize();
        let down = fwd.cross(&right);
        let rot = nalgebra::Rotation3::from_basis_unchecked(&[right, down, fwd]);
        let pose = Pose::from_parts(
            Translation3::from(eye.coords),
            UnitQuaternion::from_rotation_matrix(&rot),
        );
        let k = [200.0, 200.0, 64.0, 48.0];
        let mut depth = Vec::new();
        let mut ids = Vec::new();
        for v in 0..h {
            for u in 0..w {
                let d = rot * Vector3::new((u as f64 - k[2]) / k[0], (v as f64 - k[3]) / k[1], 1.0);
                let (z, id) = render(&eye, &d);
                depth.push(z);
                ids.push(id);
            }
        }
        View {
            camera: String::new(),
            width: w,
            height: h,
            k,
            pose,
            depth,
            ids,
            rgb: None,
            color_error: None,
        }
    }

    /// A table at z = 0, a 6 cm cube (id 5) and a 5 cm wide, 8 cm tall
    /// cylinder (id 6) on it, ray-cast.
    pub(crate) fn scene(eye: &Point3<f64>, d: &Vector3<f64>) -> (f32, u32) {
        let mut best = ((-eye.z / d.z), 0u32);
        let (lo, hi) = (Vector3::new(-0.03, -0.03, 0.0), Vector3::new(0.03, 0.03, 0.06));
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for k in 0..3 {
            let (a, b) = ((lo[k] - eye[k]) / d[k], (hi[k] - eye[k]) / d[k]);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        if t0 <= t1 && t0 < best.0 {
            best = (t0, 5);
        }
        let (c, r, top) = ([0.02, -0.13], 0.025, 0.08);
        let (ox, oy) = (eye.x - c[0], eye.y - c[1]);
        let a = d.x * d.x + d.y * d.y;
        let b = 2.0 * (ox * d.x + oy * d.y);
        let disc = b * b - 4.0 * a * (ox * ox + oy * oy - r * r);
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / (2.0 * a);
            let z = eye.z + t * d.z;
            if t > 0.0 && (0.0..=top).contains(&z) && t < best.0 {
                best = (t, 6);
            }
        }
        let t = (top - eye.z) / d.z;
        let (x, y) = (eye.x + t * d.x - c[0], eye.y + t * d.y - c[1]);
        if t > 0.0 && x * x + y * y <= r * r && t < best.0 {
            best = (t, 6);
        }
        (best.0 as f32, best.1)
    }

    pub(crate) fn cameras() -> Vec<View> {
        vec![
            view([0.5, 0.0, 0.4], scene),
            view([-0.3, 0.4, 0.4], scene),
            view([-0.3, -0.4, 0.4], scene),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::fixtures::cameras;
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn clean_views_keep_their_objects() {
        let views = cameras();
        for a in 0..views.len() {
            let labelled = views[a].ids.iter().filter(|&&id| id == 5).count();
            let out = cross_check(&views, a);
            let lost = (0..out.len()).filter(|&i| out[i] && views[a].ids[i] == 5).count();
            assert!(labelled > 100);
            assert!(
                lost * 20 < labelled,
                "camera {a}: {lost} of {labelled} true points voted out"
            );
            let edges = views[a].depth_outliers();
            let lost = edges.iter().filter(|&&x| x).count();
            assert!(
                lost * 10 < labelled,
                "camera {a}: {lost} true points flagged by depth"
            );
        }
    }

    #[test]
    fn spilled_and_flying_points_are_found() {
        let mut views = cameras();
        // Spill the cube's label two pixels to the right onto the table.
        let v0 = &mut views[0];
        let (w, h) = (v0.width, v0.height);
        let mut spilled = Vec::new();
        for v in 0..h {
            for u in 2..w {
                let i = v * w + u;
                if v0.ids[i] == 0 && (v0.ids[i - 1] == 5 || v0.ids[i - 2] == 5) {
                    spilled.push(i);
                }
            }
        }
        for &i in &spilled {
            views[0].ids[i] = 5;
        }
        let out = cross_check(&views, 0);
        let edges = views[0].depth_outliers();
        let caught = spilled.iter().filter(|&&i| out[i] || edges[i]).count();
        assert!(spilled.len() > 20);
        assert!(
            caught * 5 >= spilled.len() * 4,
            "{caught} of {} spilled pixels caught",
            spilled.len()
        );
        // What escapes is table touching the cube's foot, not table behind it.
        for &i in spilled.iter().filter(|&&i| !out[i] && !edges[i]) {
            let p = views[0].point(i).expect("a reading");
            let outside = Vector3::new(p.x.abs() - 0.03, p.y.abs() - 0.03, p.z - 0.06).map(|x| x.max(0.0));
            assert!(
                outside.norm() < 0.01,
                "a spilled point {:.3} m from the cube survives",
                outside.norm()
            );
        }
        // A point floating halfway between the cube and the table behind it.
        let mut views = cameras();
        let v0 = &mut views[0];
        let i = (0..w * h)
            .find(|&i| v0.ids[i] == 5 && i % w + 1 < w && v0.ids[i + 1] == 0)
            .expect("a silhouette pixel");
        let behind = v0.depth[i + 1];
        v0.depth[i] = 0.5 * (v0.depth[i] + behind);
        assert!(cross_check(&views, 0)[i] || views[0].depth_outliers()[i]);
    }
}
