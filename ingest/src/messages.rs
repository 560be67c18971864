//! The contract's message types, decoded from CDR. Each decoder reads
//! exactly the fields matchpolicy uses, in wire order.

use crate::cdr::{CdrError, CdrReader};

/// Nanoseconds since the epoch.
pub type Nanos = u64;

/// Schema names are compared without the `/msg/` infix, which ROS 1-style
/// writers leave out.
pub fn same_type(schema: &str, want: &str) -> bool {
    schema == want || schema.replace("/msg/", "/") == want.replace("/msg/", "/")
}

fn header(r: &mut CdrReader<'_>) -> Result<(Nanos, String), CdrError> {
    let sec = r.i32()?;
    let nsec = r.u32()?;
    let frame = r.string()?;
    Ok(((sec.max(0) as u64) * 1_000_000_000 + nsec as u64, frame))
}

pub struct Image<'a> {
    pub stamp: Nanos,
    pub frame_id: String,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub big_endian: bool,
    pub step: u32,
    pub data: &'a [u8],
}

pub fn image(payload: &[u8]) -> Result<Image<'_>, CdrError> {
    let mut r = CdrReader::new(payload)?;
    let (stamp, frame_id) = header(&mut r)?;
    Ok(Image {
        stamp,
        frame_id,
        height: r.u32()?,
        width: r.u32()?,
        encoding: r.string()?,
        big_endian: r.u8()? != 0,
        step: r.u32()?,
        data: r.bytes()?,
    })
}

pub struct CompressedImage<'a> {
    pub stamp: Nanos,
    pub frame_id: String,
    pub format: String,
    pub data: &'a [u8],
}

pub fn compressed_image(payload: &[u8]) -> Result<CompressedImage<'_>, CdrError> {
    let mut r = CdrReader::new(payload)?;
    let (stamp, frame_id) = header(&mut r)?;
    Ok(CompressedImage {
        stamp,
        frame_id,
        format: r.string()?,
        data: r.bytes()?,
    })
}

#[derive(Clone, Debug)]
pub struct CameraInfo {
    pub stamp: Nanos,
    pub frame_id: String,
    pub height: u32,
    pub width: u32,
    pub k: [f64; 9],
}

pub fn camera_info(payload: &[u8]) -> Result<CameraInfo, CdrError> {
    let mut r = CdrReader::new(payload)?;
    let (stamp, frame_id) = header(&mut r)?;
    let height = r.u32()?;
    let width = r.u32()?;
    let _model = r.string()?;
    let _d = r.f64_seq()?;
    let k = r.f64_array::<9>()?;
    Ok(CameraInfo {
        stamp,
        frame_id,
        height,
        width,
        k,
    })
}

#[derive(Clone, Debug)]
pub struct JointState {
    pub stamp: Nanos,
    pub names: Vec<String>,
    pub positions: Vec<f64>,
}

pub fn joint_state(payload: &[u8]) -> Result<JointState, CdrError> {
    let mut r = CdrReader::new(payload)?;
    let (stamp, _) = header(&mut r)?;
    Ok(JointState {
        stamp,
        names: r.strings()?,
        positions: r.f64_seq()?,
    })
}

#[derive(Clone, Debug)]
pub struct TransformStamped {
    pub stamp: Nanos,
    pub parent: String,
    pub child: String,
    pub translation: [f64; 3],
    /// x, y, z, w.
    pub rotation: [f64; 4],
}

pub fn tf_message(payload: &[u8]) -> Result<Vec<TransformStamped>, CdrError> {
    let mut r = CdrReader::new(payload)?;
    let n = r.count(16)?;
    (0..n)
        .map(|_| {
            let (stamp, parent) = header(&mut r)?;
            let child = r.string()?;
            let translation = r.f64_array::<3>()?;
            let rotation = r.f64_array::<4>()?;
            Ok(TransformStamped {
                stamp,
                parent,
                child,
                translation,
                rotation,
            })
        })
        .collect()
}

pub fn label_info(payload: &[u8]) -> Result<Vec<(u32, String)>, CdrError> {
    let mut r = CdrReader::new(payload)?;
    let _ = header(&mut r)?;
    let n = r.count(6)?;
    (0..n).map(|_| Ok((r.u16()? as u32, r.string()?))).collect()
}

pub fn string(payload: &[u8]) -> Result<String, CdrError> {
    CdrReader::new(payload)?.string()
}
