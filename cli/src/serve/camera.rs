//! The camera form of a request: per camera colour, depth, an instance
//! mask, the intrinsics and the camera's pose, and the mask's labels;
//! turned into the front end's views, which `mp-infer`'s own front end
//! then fuses ([`mp_ingest::clouds::fuse_views`]).

use mp_ingest::perception::View;
use mp_library::Pose;

use super::msgpack::{NdArray, Value};

/// Largest image accepted, pixels per camera: a 4K frame. Larger ones are
/// refused from their header (an array's shape, a JPEG's or PNG's
/// dimensions) before anything is decoded.
pub const MAX_PIXELS: usize = 3840 * 2160;
/// Cameras per request.
pub const MAX_CAMERAS: usize = 16;

fn array(cam: &Value, key: &str, name: &str) -> Result<Option<NdArray>, String> {
    match cam.get(key) {
        None | Some(Value::Nil) => Ok(None),
        Some(v) => NdArray::from_value(v)
            .ok_or_else(|| format!("camera {name}: '{key}' is not a numpy array"))?
            .map(Some)
            .map_err(|e| format!("camera {name}: '{key}': {e}")),
    }
}

fn pixels(shape: &[usize], name: &str, key: &str) -> Result<(usize, usize), String> {
    let (h, w) = match shape {
        [h, w] | [h, w, _] => (*h, *w),
        _ => {
            return Err(format!(
                "camera {name}: '{key}' has shape {shape:?}; (H, W) or (H, W, 3) is wanted"
            ));
        }
    };
    if h == 0 || w == 0 || h.saturating_mul(w) > MAX_PIXELS {
        return Err(format!(
            "camera {name}: '{key}' is {w}x{h}; at most {MAX_PIXELS} pixels are accepted"
        ));
    }
    Ok((h, w))
}

/// Colour from an (H, W, 3) uint8 array or JPEG / PNG bytes.
/// An image's height, width and pixels, row by row.
type Image = (usize, usize, Vec<[u8; 3]>);

/// Instance id to name, as a mask's labels.
pub type Labels = Vec<(u32, String)>;

fn color(cam: &Value, name: &str) -> Result<Option<Image>, String> {
    if let Some(Value::Bin(bytes)) = cam.get("color") {
        let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| format!("camera {name}: 'color': {e}"))?;
        let (w, h) = reader
            .into_dimensions()
            .map_err(|e| format!("camera {name}: 'color' is not a JPEG or PNG: {e}"))?;
        pixels(&[h as usize, w as usize], name, "color")?;
        let img = image::load_from_memory(bytes)
            .map_err(|e| format!("camera {name}: 'color': {e}"))?
            .to_rgb8();
        let px = img.pixels().map(|p| p.0).collect();
        return Ok(Some((h as usize, w as usize, px)));
    }
    let Some(a) = array(cam, "color", name)? else {
        return Ok(None);
    };
    let (h, w) = pixels(&a.shape, name, "color")?;
    if a.shape.len() != 3 || a.shape[2] != 3 || !matches!(a.dtype.as_str(), "|u1" | "<u1") {
        return Err(format!(
            "camera {name}: 'color' must be (H, W, 3) uint8 or JPEG/PNG bytes, got {:?} {}",
            a.shape, a.dtype
        ));
    }
    Ok(Some((
        h,
        w,
        a.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
    )))
}

/// The cameras of a request as views, and its labels (instance id to
/// name).
/// Labels are `None` where the cameras carry no masks (the scene is then
/// segmented from geometry).
pub fn views(req: &Value) -> Result<(Vec<View>, Option<Labels>), String> {
    let Some(Value::Array(cams)) = req.get("cameras") else {
        return Err("'cameras' is a list of camera maps (docs/serving.md)".into());
    };
    if cams.is_empty() || cams.len() > MAX_CAMERAS {
        return Err(format!("{} cameras; 1 to {MAX_CAMERAS} are accepted", cams.len()));
    }
    let mut views = Vec::new();
    let mut masked = Vec::new();
    for (c, cam) in cams.iter().enumerate() {
        let name = cam
            .get("name")
            .and_then(Value::as_str)
            .map_or_else(|| format!("camera{c}"), str::to_owned);
        let depth = array(cam, "depth", &name)?.ok_or_else(|| format!("camera {name}: no 'depth'"))?;
        let (h, w) = pixels(&depth.shape, &name, "depth")?;
        if depth.shape.len() != 2 {
            return Err(format!(
                "camera {name}: 'depth' has shape {:?}; (H, W) is wanted",
                depth.shape
            ));
        }
        let scale = match depth.dtype.as_str() {
            "<u2" => 1e-3,
            "<f4" => 1.0,
            d => {
                return Err(format!(
                    "camera {name}: 'depth' is {d}; uint16 millimetres or float32 metres"
                ));
            }
        };
        let depth: Vec<f32> = match depth.dtype.as_str() {
            "<f4" => depth
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .map(|z| if z.is_finite() && z > 0.0 { z } else { 0.0 })
                .collect(),
            _ => depth
                .to_f64()
                .map_err(|e| format!("camera {name}: 'depth': {e}"))?
                .into_iter()
                .map(|z| (z * scale) as f32)
                .collect(),
        };
        let ids: Vec<u32> = match array(cam, "mask", &name)? {
            Some(mask) => {
                if mask.shape != [h, w] || !matches!(mask.dtype.as_str(), "|u1" | "<u1" | "<u2" | "<u4") {
                    return Err(format!(
                        "camera {name}: 'mask' must be ({h}, {w}) uint8, uint16 or uint32, got {:?} {}",
                        mask.shape, mask.dtype
                    ));
                }
                masked.push(true);
                mask.to_f64()
                    .map_err(|e| format!("camera {name}: 'mask': {e}"))?
                    .into_iter()
                    .map(|v| v as u32)
                    .collect()
            }
            None => {
                masked.push(false);
                vec![0; h * w]
            }
        };
        let rgb = match color(cam, &name)? {
            None => None,
            Some((ch, cw, px)) if (ch, cw) == (h, w) => Some(px),
            Some((ch, cw, _)) => {
                return Err(format!("camera {name}: colour is {cw}x{ch}, depth {w}x{h}"));
            }
        };
        let k = array(cam, "K", &name)?.ok_or_else(|| format!("camera {name}: no 'K'"))?;
        let k = k.to_f64().map_err(|e| format!("camera {name}: 'K': {e}"))?;
        let [fx, _, cx, _, fy, cy, ..] = k[..] else {
            return Err(format!("camera {name}: 'K' is 3x3"));
        };
        if k.len() != 9 {
            return Err(format!("camera {name}: 'K' is 3x3"));
        }
        let pose = pose_of(cam, "pose", &format!("camera {name}"))?
            .ok_or_else(|| format!("camera {name}: no 'pose' (world from the optical frame)"))?;
        views.push(View::from_parts(
            name,
            w,
            h,
            [fx, fy, cx, cy],
            pose,
            depth,
            ids,
            rgb,
        )?);
    }
    if masked.iter().any(|&m| m) != masked.iter().all(|&m| m) {
        return Err("either every camera carries a 'mask' or none does".into());
    }
    if !masked.first().copied().unwrap_or(false) {
        return Ok((views, None));
    }
    let labels = match req.get("labels") {
        Some(Value::Map(m)) => m
            .iter()
            .map(|(k, v)| {
                let id = k
                    .as_u64()
                    .or_else(|| k.as_str().and_then(|s| s.parse().ok()))
                    .and_then(|i| u32::try_from(i).ok());
                match (id, v.as_str()) {
                    (Some(id), Some(n)) => Ok((id, n.to_owned())),
                    _ => Err("'labels' maps instance ids to names".to_owned()),
                }
            })
            .collect::<Result<Vec<_>, _>>()?,
        _ => return Err("masked cameras need 'labels' (instance id to name)".into()),
    };
    Ok((views, Some(labels)))
}

/// A pose from a (4, 4) array under `key`; its rotation from
/// `<key>_quaternion` (x, y, z, w) where given, as the sender holds it (a
/// pose rebuilt from a matrix is a rounding away from the one that made
/// it).
pub fn pose_of(v: &Value, key: &str, what: &str) -> Result<Option<Pose>, String> {
    let Some(a) = array(v, key, what)? else {
        return Ok(None);
    };
    let m: [f64; 16] = a
        .to_f64()
        .map_err(|e| format!("{what}: '{key}': {e}"))?
        .try_into()
        .map_err(|_| format!("{what}: '{key}' is 4x4"))?;
    if !mp_library::pose::is_rigid(&m) {
        return Err(format!("{what}: '{key}' is not a finite rigid transform"));
    }
    let quaternion = array(v, &format!("{key}_quaternion"), what)?
        .and_then(|q| q.to_f64().ok())
        .and_then(|q| <[f64; 4]>::try_from(q).ok())
        .filter(|q| {
            q.iter().all(|x| x.is_finite()) && (q.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-9
        });
    Ok(Some(match quaternion {
        Some([x, y, z, w]) => Pose::from_parts(
            nalgebra::Translation3::new(m[3], m[7], m[11]),
            nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(w, x, y, z)),
        ),
        None => mp_library::pose::from_row_major(&m),
    }))
}

/// A pose as a request carries it: the (4, 4) matrix, and its quaternion.
pub fn pose_values(key: &str, p: &Pose) -> [(Value, Value); 2] {
    let q = p.rotation.quaternion();
    [
        (
            Value::str(key),
            NdArray::from_f64(vec![4, 4], &mp_library::pose::to_row_major(p)).to_value(),
        ),
        (
            Value::str(format!("{key}_quaternion")),
            NdArray::from_f64(vec![4], &[q.i, q.j, q.k, q.w]).to_value(),
        ),
    ]
}

/// A camera request's map for one view (what `mp-serve replay --cameras`
/// sends): depth float32 metres, the pose and its quaternion, colour
/// uint8, and with `masked` the mask as uint32.
pub fn view_value(v: &View, masked: bool) -> Value {
    let (w, h) = (v.width, v.height);
    let k = v.intrinsics();
    let mut m = vec![
        (Value::str("name"), Value::str(v.camera.clone())),
        (
            Value::str("depth"),
            NdArray::from_f32(vec![h, w], &v.depth).to_value(),
        ),
        (
            Value::str("K"),
            NdArray::from_f64(vec![3, 3], &[k[0], 0.0, k[2], 0.0, k[1], k[3], 0.0, 0.0, 1.0]).to_value(),
        ),
    ];
    m.extend(pose_values("pose", &v.pose));
    if masked {
        m.push((
            Value::str("mask"),
            NdArray {
                dtype: "<u4".into(),
                shape: vec![h, w],
                data: v.ids.iter().flat_map(|i| i.to_le_bytes()).collect(),
            }
            .to_value(),
        ));
    }
    if let Some(rgb) = &v.rgb {
        m.push((
            Value::str("color"),
            NdArray {
                dtype: "|u1".into(),
                shape: vec![h, w, 3],
                data: rgb.iter().flatten().copied().collect(),
            }
            .to_value(),
        ));
    }
    Value::Map(m)
}
