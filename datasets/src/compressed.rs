//! image_transport's compressed encodings, for `generate --compressed`:
//! jpeg colour, png masks, and compressed_depth_image_transport's
//! `compressedDepth png` (a 12-byte config header, then a 16-bit PNG).

use std::io::Cursor;

use image::codecs::jpeg::JpegEncoder;
use image::{DynamicImage, ExtendedColorType, ImageBuffer, ImageFormat, Luma};

/// JPEG of interleaved RGB at `quality` (1-100).
pub fn jpeg(rgb: &[u8], width: u32, height: u32, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, quality)
        .encode(rgb, width, height, ExtendedColorType::Rgb8)
        .expect("an in-memory jpeg of a whole frame encodes");
    out
}

fn png(img: DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .expect("an in-memory png of a whole frame encodes");
    out
}

/// PNG of 8-bit gray.
pub fn png8(px: &[u8], width: u32, height: u32) -> Vec<u8> {
    png(DynamicImage::ImageLuma8(
        ImageBuffer::<Luma<u8>, _>::from_raw(width, height, px.to_vec()).expect("size"),
    ))
}

/// PNG of 16-bit gray.
pub fn png16(px: &[u16], width: u32, height: u32) -> Vec<u8> {
    png(DynamicImage::ImageLuma16(
        ImageBuffer::<Luma<u16>, _>::from_raw(width, height, px.to_vec()).expect("size"),
    ))
}

/// The transport's defaults: depth quantisation 100, maximum depth 10 m.
const QUANTISATION: f32 = 100.0;
const MAX_DEPTH: f32 = 10.0;

fn header(format: i32, a: f32, b: f32) -> Vec<u8> {
    let mut h = Vec::with_capacity(12);
    h.extend(format.to_le_bytes());
    h.extend(a.to_le_bytes());
    h.extend(b.to_le_bytes());
    h
}

/// `16UC1; compressedDepth png` of millimetre depth.
pub fn compressed_depth_16(mm: &[u16], width: u32, height: u32) -> Vec<u8> {
    let mut out = header(0, 0.0, 0.0);
    out.extend(png16(mm, width, height));
    out
}

/// `32FC1; compressedDepth png` of metric depth (0 = no reading), stored
/// as the transport does: inverse depth `A / d + B`, 0 for none or beyond
/// the maximum.
pub fn compressed_depth_32(metres: &[f32], width: u32, height: u32) -> Vec<u8> {
    let a = QUANTISATION * (QUANTISATION + 1.0);
    let b = 1.0 - a / MAX_DEPTH;
    let q: Vec<u16> = metres
        .iter()
        .map(|&d| {
            if d.is_finite() && d > 0.0 && d < MAX_DEPTH {
                (a / d + b).round().clamp(1.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let mut out = header(0, a, b);
    out.extend(png16(&q, width, height));
    out
}
