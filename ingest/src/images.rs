//! Images as robots record them, decoded to what the front end uses:
//! depth in metres, instance ids, RGB.
//!
//! Three envelopes carry them: ROS 2 `sensor_msgs/msg/Image` (raw pixels),
//! `sensor_msgs/msg/CompressedImage` (image_transport's `compressed`, and
//! compressed_depth_image_transport's `compressedDepth`), and Foxglove's
//! `RawImage` / `CompressedImage` (see [`crate::foxglove`]). Each is first
//! read into an [`ImageMsg`], the same for all, then decoded by role.
//!
//! Nothing is sized from a header before the data is known to hold it:
//! raw rows are checked against the payload, and the codecs run under
//! [`LIMITS`], so a corrupted or hostile size is an error, not an
//! allocation of terabytes.

use std::borrow::Cow;
use std::io::Cursor;

use image::{DynamicImage, ImageFormat, ImageReader, Limits};

use crate::messages::{self, Nanos, same_type};

/// One image message, whatever its envelope.
#[derive(Clone, Debug)]
pub struct ImageMsg<'a> {
    pub stamp: Nanos,
    pub frame_id: String,
    pub body: Encoded<'a>,
}

#[derive(Clone, Debug)]
pub enum Encoded<'a> {
    Raw(Raw<'a>),
    /// A compressed payload and its `format` string ("jpeg",
    /// "bgr8; jpeg compressed bgr8", "16UC1; compressedDepth png", ...).
    Compressed {
        format: String,
        data: Cow<'a, [u8]>,
    },
}

/// Raw pixels: `height` rows of `step` bytes.
#[derive(Clone, Debug)]
pub struct Raw<'a> {
    pub width: u32,
    pub height: u32,
    pub encoding: String,
    pub big_endian: bool,
    pub step: u32,
    pub data: Cow<'a, [u8]>,
}

/// Decoded pixels, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Raster<T> {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<T>,
}

/// The largest image a codec may produce: 16k × 16k pixels and 1 GiB,
/// far above any depth camera, far below what a flipped header can claim.
pub const LIMITS: (u32, u64) = (16_384, 1 << 30);

/// Whether a channel of this schema carries images (its payloads are left
/// out of the first pass over a recording).
pub fn is_image_schema(schema: &str) -> bool {
    same_type(schema, "sensor_msgs/msg/Image")
        || same_type(schema, "sensor_msgs/msg/CompressedImage")
        || schema == "foxglove.RawImage"
        || schema == "foxglove.CompressedImage"
}

/// Reads one message of a channel with this schema and message encoding.
/// `schema_data` is the channel's schema (Foxglove protobuf needs it).
pub fn parse<'a>(
    schema: &str,
    message_encoding: &str,
    schema_data: &[u8],
    payload: &'a [u8],
) -> Result<ImageMsg<'a>, String> {
    if message_encoding == "cdr" {
        if same_type(schema, "sensor_msgs/msg/Image") {
            let m = messages::image(payload).map_err(|e| e.to_string())?;
            return Ok(ImageMsg {
                stamp: m.stamp,
                frame_id: m.frame_id,
                body: Encoded::Raw(Raw {
                    width: m.width,
                    height: m.height,
                    encoding: m.encoding,
                    big_endian: m.big_endian,
                    step: m.step,
                    data: Cow::Borrowed(m.data),
                }),
            });
        }
        if same_type(schema, "sensor_msgs/msg/CompressedImage") {
            let m = messages::compressed_image(payload).map_err(|e| e.to_string())?;
            return Ok(ImageMsg {
                stamp: m.stamp,
                frame_id: m.frame_id,
                body: Encoded::Compressed {
                    format: m.format,
                    data: Cow::Borrowed(m.data),
                },
            });
        }
    }
    if schema.starts_with("foxglove.") {
        return crate::foxglove::image(schema, message_encoding, schema_data, payload);
    }
    Err(format!(
        "schema '{schema}' in encoding '{message_encoding}' is not an image type this reader knows \
         (sensor_msgs/msg/Image or CompressedImage in cdr, foxglove.RawImage or CompressedImage)"
    ))
}

/// A raw image's rows, checked to fit its data.
struct Rows<'a> {
    width: usize,
    height: usize,
    step: usize,
    big_endian: bool,
    data: &'a [u8],
}

impl<'a> Rows<'a> {
    fn new(raw: &'a Raw<'_>, bytes_per_pixel: usize) -> Result<Self, String> {
        let (width, height, what, data) = (raw.width, raw.height, &raw.encoding, &raw.data[..]);
        let (w, h, step) = (width as usize, height as usize, raw.step as usize);
        if w == 0 || h == 0 {
            return Err(format!("empty {width}x{height} image"));
        }
        let row = w.checked_mul(bytes_per_pixel).ok_or("image width overflows")?;
        let need = step
            .checked_mul(h - 1)
            .and_then(|x| x.checked_add(row))
            .ok_or("image size overflows")?;
        if step < row || data.len() < need {
            return Err(format!(
                "{width}x{height} {what} image with step {step} needs {need} bytes, has {}",
                data.len()
            ));
        }
        // Rows are padded for alignment by a few bytes, never by a whole
        // row, and a message holds exactly its rows: anything else is an
        // encoding that does not describe the data (16-bit depth declared
        // 32FC1, colour declared mono8), which would decode to garbage.
        if step - row >= row.max(64) {
            return Err(format!(
                "{width}x{height} {what} image has step {step}, at least twice its {row}-byte rows: the encoding does not match the data"
            ));
        }
        if data.len() > step.saturating_mul(h) {
            return Err(format!(
                "{width}x{height} {what} image with step {step} holds {} bytes, more than its {} rows need: the encoding does not match the data",
                data.len(),
                h
            ));
        }
        Ok(Self {
            width: w,
            height: h,
            step,
            big_endian: raw.big_endian,
            data,
        })
    }

    /// Pixel `u` of row `v` as `bytes_per_pixel` bytes.
    fn pixel(&self, u: usize, v: usize, n: usize) -> &'a [u8] {
        let at = v * self.step + u * n;
        &self.data[at..at + n]
    }

    fn map<T>(&self, n: usize, f: impl Fn(&[u8], bool) -> T) -> Raster<T> {
        let mut pixels = Vec::with_capacity(self.width * self.height);
        for v in 0..self.height {
            for u in 0..self.width {
                pixels.push(f(self.pixel(u, v, n), self.big_endian));
            }
        }
        Raster {
            width: self.width,
            height: self.height,
            pixels,
        }
    }
}

fn u16_of(b: &[u8], big: bool) -> u16 {
    let a = [b[0], b[1]];
    if big {
        u16::from_be_bytes(a)
    } else {
        u16::from_le_bytes(a)
    }
}

fn u32_of(b: &[u8], big: bool) -> u32 {
    let a = [b[0], b[1], b[2], b[3]];
    if big {
        u32::from_be_bytes(a)
    } else {
        u32::from_le_bytes(a)
    }
}

/// The codec a `format` string names: image_transport writes
/// "<encoding>; <codec> compressed <encoding>", other writers the bare
/// codec name.
fn codec(format: &str) -> Option<ImageFormat> {
    let f = format.to_ascii_lowercase();
    if f.contains("png") {
        Some(ImageFormat::Png)
    } else if f.contains("jpeg") || f.contains("jpg") {
        Some(ImageFormat::Jpeg)
    } else {
        None
    }
}

/// Decodes a PNG or JPEG payload under [`LIMITS`].
fn decode_codec(data: &[u8], format: ImageFormat) -> Result<DynamicImage, String> {
    let mut reader = ImageReader::with_format(Cursor::new(data), format);
    let mut limits = Limits::default();
    limits.max_image_width = Some(LIMITS.0);
    limits.max_image_height = Some(LIMITS.0);
    limits.max_alloc = Some(LIMITS.1);
    reader.limits(limits);
    reader
        .decode()
        .map_err(|e| format!("{format:?} payload does not decode ({e})"))
}

/// A 16-bit gray PNG (`what` names it in errors).
fn png_gray16(data: &[u8], what: &str) -> Result<Raster<u16>, String> {
    match decode_codec(data, ImageFormat::Png)? {
        DynamicImage::ImageLuma16(g) => Ok(Raster {
            width: g.width() as usize,
            height: g.height() as usize,
            pixels: g.into_raw(),
        }),
        img => Err(format!("{what} png is {:?}, not 16-bit gray", img.color())),
    }
}

impl<T> Raster<T> {
    fn map<U>(self, f: impl Fn(T) -> U) -> Raster<U> {
        Raster {
            width: self.width,
            height: self.height,
            pixels: self.pixels.into_iter().map(f).collect(),
        }
    }
}

/// compressed_depth_image_transport's header before the PNG: the
/// compression format (0 = inverse depth) and the two quantisation
/// parameters, little-endian as the publishing machine wrote them.
const DEPTH_HEADER: usize = 12;

/// Depth in metres (0 = no reading). `depth_scale` is metres per unit of
/// 16-bit depth.
pub fn depth(msg: &ImageMsg<'_>, depth_scale: f64) -> Result<Raster<f32>, String> {
    let clean = |d: f64| if d.is_finite() && d > 0.0 { d as f32 } else { 0.0 };
    match &msg.body {
        Encoded::Raw(raw) => {
            let n = match raw.encoding.as_str() {
                "16UC1" | "mono16" => 2,
                "32FC1" => 4,
                e => return Err(format!("depth encoding '{e}' is not 16UC1, mono16 or 32FC1")),
            };
            let rows = Rows::new(raw, n)?;
            Ok(if n == 2 {
                rows.map(2, |b, big| clean(u16_of(b, big) as f64 * depth_scale))
            } else {
                rows.map(4, |b, big| clean(f32::from_bits(u32_of(b, big)) as f64))
            })
        }
        Encoded::Compressed { format, data } => {
            let f = format.to_ascii_lowercase();
            let Some(spec) = f.split(';').nth(1).filter(|s| s.contains("compresseddepth")) else {
                // A plain PNG of 16-bit depth (Foxglove writers, and
                // image_transport's `compressed` on a 16UC1 image).
                if codec(&f) != Some(ImageFormat::Png) {
                    return Err(format!(
                        "compressed depth format '{format}' is not 'compressedDepth png' or a 16-bit png (jpeg would corrupt depth)"
                    ));
                }
                return Ok(png_gray16(data, "depth")?.map(|d| clean(d as f64 * depth_scale)));
            };
            // ROS 1 and early ROS 2 write "16UC1; compressedDepth" for png.
            if spec.contains("rvl") {
                return Err(format!(
                    "compressedDepth codec in '{format}' is rvl; only png is read"
                ));
            }
            let source_encoding = f.split(';').next().unwrap_or("").trim().to_owned();
            let head = data
                .get(..DEPTH_HEADER)
                .ok_or("compressedDepth payload is shorter than its 12-byte header")?;
            let png = &data[DEPTH_HEADER..];
            let kind = i32::from_le_bytes([head[0], head[1], head[2], head[3]]);
            let qa = f32::from_le_bytes([head[4], head[5], head[6], head[7]]) as f64;
            let qb = f32::from_le_bytes([head[8], head[9], head[10], head[11]]) as f64;
            let q = png_gray16(png, "compressedDepth")?;
            match source_encoding.as_str() {
                "16uc1" | "mono16" => Ok(q.map(|d| clean(d as f64 * depth_scale))),
                "32fc1" => {
                    if kind != 0 {
                        return Err(format!(
                            "compressedDepth 32FC1 with compression format {kind}, not inverse depth (0)"
                        ));
                    }
                    if !(qa.is_finite() && qb.is_finite() && qa > 0.0) {
                        return Err(format!("compressedDepth quantisation ({qa}, {qb}) is not usable"));
                    }
                    // The publisher stored q = A / d + B; 0 = no reading.
                    Ok(q.map(|q| if q == 0 { 0.0 } else { clean(qa / (q as f64 - qb)) }))
                }
                e => Err(format!(
                    "compressedDepth source encoding '{e}' is not 16UC1 or 32FC1"
                )),
            }
        }
    }
}

/// Instance ids (0 = background). A lossy codec is refused: it would
/// blend ids at every edge into ids of other objects.
pub fn ids(msg: &ImageMsg<'_>) -> Result<Raster<u32>, String> {
    match &msg.body {
        Encoded::Raw(raw) => {
            let n = match raw.encoding.as_str() {
                "mono8" | "8UC1" => 1,
                "mono16" | "16UC1" => 2,
                "32SC1" => 4,
                e => return Err(format!("mask encoding '{e}' is not mono8, mono16 or 32SC1")),
            };
            let rows = Rows::new(raw, n)?;
            Ok(match n {
                1 => rows.map(1, |b, _| b[0] as u32),
                2 => rows.map(2, |b, big| u16_of(b, big) as u32),
                _ => rows.map(4, u32_of),
            })
        }
        Encoded::Compressed { format, data } => {
            match codec(format) {
                Some(ImageFormat::Png) => {}
                Some(_) => {
                    return Err(format!(
                        "mask format '{format}' is lossy: instance ids would be corrupted at every edge; record masks as png"
                    ));
                }
                None => return Err(format!("mask format '{format}' is not png")),
            }
            let img = decode_codec(data, ImageFormat::Png)?;
            let (w, h) = (img.width() as usize, img.height() as usize);
            let pixels: Vec<u32> = match img {
                DynamicImage::ImageLuma8(g) => g.into_raw().into_iter().map(u32::from).collect(),
                DynamicImage::ImageLuma16(g) => g.into_raw().into_iter().map(u32::from).collect(),
                other => {
                    return Err(format!("mask png is {:?}, not 8- or 16-bit gray", other.color()));
                }
            };
            Ok(Raster {
                width: w,
                height: h,
                pixels,
            })
        }
    }
}

/// RGB colour.
pub fn rgb(msg: &ImageMsg<'_>) -> Result<Raster<[u8; 3]>, String> {
    match &msg.body {
        Encoded::Raw(raw) => {
            let (n, o): (usize, [usize; 3]) = match raw.encoding.as_str() {
                "rgb8" => (3, [0, 1, 2]),
                "bgr8" => (3, [2, 1, 0]),
                "rgba8" => (4, [0, 1, 2]),
                "bgra8" => (4, [2, 1, 0]),
                "mono8" => (1, [0, 0, 0]),
                e => {
                    return Err(format!(
                        "colour encoding '{e}' is not rgb8, bgr8, rgba8, bgra8 or mono8"
                    ));
                }
            };
            let rows = Rows::new(raw, n)?;
            Ok(rows.map(n, |p, _| [p[o[0]], p[o[1]], p[o[2]]]))
        }
        Encoded::Compressed { format, data } => {
            let Some(c) = codec(format) else {
                return Err(format!("colour format '{format}' is not jpeg or png"));
            };
            let img = decode_codec(data, c)?.into_rgb8();
            let (w, h) = (img.width() as usize, img.height() as usize);
            let pixels = img
                .into_raw()
                .chunks_exact(3)
                .map(|p| [p[0], p[1], p[2]])
                .collect();
            Ok(Raster {
                width: w,
                height: h,
                pixels,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw<'a>(width: u32, height: u32, step: u32, encoding: &str, data: &'a [u8]) -> ImageMsg<'a> {
        ImageMsg {
            stamp: 0,
            frame_id: String::new(),
            body: Encoded::Raw(Raw {
                width,
                height,
                encoding: encoding.into(),
                big_endian: false,
                step,
                data: Cow::Borrowed(data),
            }),
        }
    }

    fn compressed<'a>(format: &str, data: Vec<u8>) -> ImageMsg<'a> {
        ImageMsg {
            stamp: 0,
            frame_id: String::new(),
            body: Encoded::Compressed {
                format: format.into(),
                data: Cow::Owned(data),
            },
        }
    }

    fn png_gray16(w: u32, h: u32, px: &[u16]) -> Vec<u8> {
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, px.to_vec()).expect("buffer");
        let mut out = Vec::new();
        DynamicImage::ImageLuma16(img)
            .write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
            .expect("png");
        out
    }

    #[test]
    fn headers_are_checked_against_the_data_before_use() {
        let data = vec![0u8; 4 * 3 * 2];
        assert_eq!(
            depth(&raw(4, 3, 8, "16UC1", &data), 0.001)
                .expect("fits")
                .pixels
                .len(),
            12
        );
        // Short data, a step shorter than a row, and claims far beyond the
        // data (the loops over them would hang) are refused.
        let e = depth(&raw(4, 4, 8, "16UC1", &data), 0.001).unwrap_err();
        assert!(e.contains("needs 32 bytes, has 24"), "{e}");
        assert!(depth(&raw(4, 3, 6, "16UC1", &data), 0.001).is_err());
        assert!(depth(&raw(100_000, 100_000, 200_000, "16UC1", &data), 0.001).is_err());
        assert!(depth(&raw(u32::MAX, u32::MAX, u32::MAX, "32FC1", &data), 0.001).is_err());
        assert!(ids(&raw(0, u32::MAX, 0, "mono8", &data)).is_err());
        let e = depth(&raw(4, 3, 8, "8UC3", &data), 0.001).unwrap_err();
        assert!(e.contains("'8UC3'"), "{e}");
    }

    /// An encoding that does not describe the data is refused, not decoded
    /// to a garbage demo: 16-bit depth declared 32FC1 (rows too short),
    /// 32-bit data declared 16UC1 (rows twice as long as the pixels), an
    /// rgb8 image declared mono8 (three times too much data).
    #[test]
    fn encodings_that_do_not_match_the_data_are_refused() {
        let d16 = vec![0u8; 4 * 3 * 2];
        assert!(
            depth(&raw(4, 3, 8, "32FC1", &d16), 0.001)
                .unwrap_err()
                .contains("needs")
        );
        let d32 = vec![0u8; 64 * 3 * 4];
        let e = depth(&raw(64, 3, 256, "16UC1", &d32), 0.001).unwrap_err();
        assert!(e.contains("does not match"), "{e}");
        let rgb = vec![0u8; 64 * 3 * 3];
        let e = ids(&raw(64, 3, 64, "mono8", &rgb)).unwrap_err();
        assert!(e.contains("does not match"), "{e}");
        // Alignment padding is fine.
        let padded = vec![0u8; 3 * 16];
        assert_eq!(
            depth(&raw(5, 3, 16, "16UC1", &padded), 0.001)
                .expect("padded")
                .pixels
                .len(),
            15
        );
    }

    /// compressed_depth_image_transport's layout, written here from its
    /// definition (a 12-byte ConfigHeader { int32 format; float
    /// depthParam[2]; } then a 16-bit PNG), not by our writer.
    #[test]
    fn compressed_depth_follows_the_transports_definition() {
        let mm: Vec<u16> = vec![0, 500, 1000, 1234, 65535, 700];
        let mut payload = vec![0u8; 12];
        payload.extend(png_gray16(3, 2, &mm));
        let d = depth(&compressed("16UC1; compressedDepth png", payload.clone()), 0.001).expect("16UC1");
        assert_eq!((d.width, d.height), (3, 2));
        assert_eq!(d.pixels[0], 0.0);
        assert!((d.pixels[3] - 1.234).abs() < 1e-6);
        // The ROS 1 format string names no codec: png.
        assert_eq!(
            depth(&compressed("16UC1; compressedDepth", payload), 0.001)
                .expect("ros1")
                .pixels,
            d.pixels
        );

        // 32FC1: q = A / d + B with the publisher's defaults (quantisation
        // 100, max depth 10 m), 0 = no reading.
        let (qa, qb) = (100.0f32 * 101.0, 1.0 - 100.0f32 * 101.0 / 10.0);
        let truth = [0.0f32, 0.35, 0.8, 1.5, 3.0, 9.0];
        let q: Vec<u16> = truth
            .iter()
            .map(|&d| if d == 0.0 { 0 } else { (qa / d + qb).round() as u16 })
            .collect();
        let mut payload = Vec::new();
        payload.extend(0i32.to_le_bytes());
        payload.extend(qa.to_le_bytes());
        payload.extend(qb.to_le_bytes());
        payload.extend(png_gray16(3, 2, &q));
        let d = depth(&compressed("32FC1; compressedDepth png", payload.clone()), 0.001).expect("32FC1");
        for (got, want) in d.pixels.iter().zip(truth) {
            // Inverse-depth quantisation: steps of d²/A.
            assert!((got - want).abs() <= want * want / qa + 1e-6, "{got} vs {want}");
        }
        assert!(
            depth(&compressed("32FC1; compressedDepth rvl", payload), 0.001)
                .unwrap_err()
                .contains("rvl")
        );
        assert!(depth(&compressed("16UC1; compressedDepth png", vec![0; 5]), 0.001).is_err());
        let e = depth(&compressed("bgr8; jpeg compressed bgr8", vec![0; 50]), 0.001).unwrap_err();
        assert!(e.contains("jpeg would corrupt depth"), "{e}");
    }

    #[test]
    fn masks_must_be_lossless() {
        let ids16: Vec<u16> = vec![0, 3, 3, 7];
        let m = ids(&compressed("png", png_gray16(2, 2, &ids16))).expect("png mask");
        assert_eq!(m.pixels, vec![0, 3, 3, 7]);
        let e = ids(&compressed("mono8; jpeg compressed mono8", vec![0; 10])).unwrap_err();
        assert!(e.contains("lossy"), "{e}");
    }

    #[test]
    fn jpeg_colour_decodes_and_garbage_is_an_error() {
        let img = image::RgbImage::from_fn(16, 8, |u, _| image::Rgb([(u * 15) as u8, 100, 200]));
        let mut jpg = Vec::new();
        DynamicImage::ImageRgb8(img)
            .write_to(&mut Cursor::new(&mut jpg), ImageFormat::Jpeg)
            .expect("jpeg");
        let c = rgb(&compressed("bgr8; jpeg compressed bgr8", jpg)).expect("jpeg");
        assert_eq!((c.width, c.height), (16, 8));
        let p = c.pixels[8];
        assert!(
            (p[0] as i32 - 120).abs() < 12
                && (p[1] as i32 - 100).abs() < 12
                && (p[2] as i32 - 200).abs() < 12,
            "{p:?}"
        );
        assert!(rgb(&compressed("jpeg", vec![0xff, 0xd8, 0, 1, 2])).is_err());
        assert!(
            rgb(&compressed("webp", vec![0; 4]))
                .unwrap_err()
                .contains("'webp'")
        );
    }
}
