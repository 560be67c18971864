//! Opening a recording: an MCAP file or a rosbag2 directory (see
//! [`FileBytes`] for how its bytes are held), read once for the small topics (TF, joint states, labels, annotations,
//! camera intrinsics), with image streams discovered and counted.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use rayon::prelude::*;

use crate::messages::{self, CameraInfo, JointState, Nanos, same_type};
use crate::profile::{CameraTopics, Profile};
use crate::tf::TfBuffer;

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error("{path}: not an MCAP file or rosbag2 directory ({reason})")]
    NotMcap { path: PathBuf, reason: String },
    #[error("{path}: no .mcap file in this directory")]
    EmptyBag { path: PathBuf },
}

#[derive(Clone, Debug)]
pub struct Channel {
    pub topic: String,
    pub schema: String,
    pub encoding: String,
    pub count: usize,
    pub first: Nanos,
    pub last: Nanos,
}

/// One camera's four streams.
#[derive(Clone, Debug)]
pub struct CameraStreams {
    pub name: String,
    pub topics: CameraTopics,
    pub info: Option<CameraInfo>,
}

pub struct Session {
    pub path: PathBuf,
    pub files: Vec<PathBuf>,
    pub channels: BTreeMap<String, Channel>,
    pub start: Nanos,
    pub end: Nanos,
    pub tf: TfBuffer,
    pub joints: Vec<JointState>,
    pub labels: BTreeMap<u32, String>,
    /// (stamp, text) on the keyframes topic.
    pub annotations: Vec<(Nanos, String)>,
    pub task: Option<String>,
    pub cameras: Vec<CameraStreams>,
    /// Problems that did not stop reading: bad messages skipped, a cut-off
    /// file read up to the cut, type mismatches.
    pub warnings: Vec<String>,
    /// Protobuf descriptors of the Foxglove channels, decoded once.
    decoder: crate::foxglove::Decoder,
}

/// A recording file's bytes: read into memory up to [`READ_LIMIT`], mapped
/// above it. A file that shrinks while it is read (still being copied,
/// rotated) then only comes out short, and is read as a cut-off file; a
/// mapped file that shrinks raises SIGBUS and the process dies, which only
/// files over the limit still risk.
pub enum FileBytes {
    Read(Vec<u8>),
    Mapped(Mmap),
}

/// Files up to this size (1 GiB) are read rather than mapped.
pub const READ_LIMIT: u64 = 1 << 30;

impl std::ops::Deref for FileBytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            FileBytes::Read(v) => v,
            FileBytes::Mapped(m) => m,
        }
    }
}

/// Opens `path` as [`FileBytes`].
pub fn file_bytes(path: &Path) -> std::io::Result<FileBytes> {
    use std::io::Read;
    let f = std::fs::File::open(path)?;
    let len = f.metadata()?.len();
    if len <= READ_LIMIT {
        let mut v = Vec::with_capacity(len as usize);
        (&f).take(READ_LIMIT).read_to_end(&mut v)?;
        return Ok(FileBytes::Read(v));
    }
    // SAFETY: a read-only map that lives only while the file is read; the
    // readers bounds-check every record. Truncation while mapped raises
    // SIGBUS (see `FileBytes`).
    Ok(FileBytes::Mapped(unsafe { Mmap::map(&f) }?))
}

/// The `relative_file_paths` list of a rosbag2 `metadata.yaml`: the bag's
/// own files, in order. Only this one block sequence of plain scalars is
/// read (what rosbag2 and `rosbags` write); `None` when the key is absent.
fn bag_file_list(yaml: &str) -> Option<Vec<String>> {
    let mut lines = yaml.lines();
    let indent = |l: &str| l.len() - l.trim_start().len();
    let key = lines.by_ref().find(|l| l.trim() == "relative_file_paths:")?;
    let base = indent(key);
    let mut out = Vec::new();
    for l in lines {
        let t = l.trim();
        if t.is_empty() {
            continue;
        }
        match t.strip_prefix("- ") {
            Some(item) if indent(l) >= base => {
                out.push(item.trim().trim_matches(|c| c == '\'' || c == '"').to_owned());
            }
            _ => break,
        }
    }
    Some(out)
}

/// The MCAP files of `path`: itself, or a rosbag2 directory's files as its
/// `metadata.yaml` lists them (stray .mcap files beside them are left out,
/// with a warning; without a metadata.yaml, every .mcap file, sorted).
pub fn mcap_files(path: &Path) -> Result<(Vec<PathBuf>, Vec<String>), SessionError> {
    if !path.is_dir() {
        return Ok((vec![path.to_owned()], Vec::new()));
    }
    let rd = std::fs::read_dir(path).map_err(|source| {
        SessionError::Io(mp_library::IoError {
            path: path.to_owned(),
            source,
        })
    })?;
    let mut found: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    found.sort();
    let mut warnings = Vec::new();
    let meta = path.join("metadata.yaml");
    let listed = std::fs::read_to_string(&meta)
        .ok()
        .and_then(|y| bag_file_list(&y));
    let files = match listed {
        Some(names) if !names.is_empty() => {
            let files: Vec<PathBuf> = names.iter().map(|n| path.join(n)).collect();
            for f in &files {
                if !f.is_file() {
                    warnings.push(format!(
                        "{}: lists {}, which is missing; the bag is read without it",
                        meta.display(),
                        f.display()
                    ));
                }
            }
            for f in found.iter().filter(|f| !files.contains(f)) {
                warnings.push(format!(
                    "{}: not listed in {}; left out of the session",
                    f.display(),
                    meta.display()
                ));
            }
            files.into_iter().filter(|f| f.is_file()).collect()
        }
        _ => found,
    };
    if files.is_empty() {
        return Err(SessionError::EmptyBag {
            path: path.to_owned(),
        });
    }
    Ok((files, warnings))
}

/// Camera namespaces from the CameraInfo topics, and their streams by the
/// contract's default names.
fn discover_cameras(channels: &BTreeMap<String, Channel>) -> Vec<CameraStreams> {
    let mut out = Vec::new();
    for ch in channels.values() {
        if !same_type(&ch.schema, "sensor_msgs/msg/CameraInfo") && ch.schema != "foxglove.CameraCalibration" {
            continue;
        }
        let ns = [
            "/color/camera_info",
            "/camera_info",
            "/color/calibration",
            "/calibration",
        ]
        .iter()
        .find_map(|s| ch.topic.strip_suffix(s))
        .unwrap_or(&ch.topic)
        .to_owned();
        let pick = |cands: &[String]| cands.iter().find(|c| channels.contains_key(*c)).cloned();
        // Raw topics first: where both exist, nothing is lost to a codec.
        let color = pick(&[
            format!("{ns}/color/image_raw"),
            format!("{ns}/image_raw"),
            format!("{ns}/rgb"),
            format!("{ns}/color/image_raw/compressed"),
            format!("{ns}/image_raw/compressed"),
        ]);
        let depth = pick(&[
            format!("{ns}/aligned_depth_to_color/image_raw"),
            format!("{ns}/depth/image_raw"),
            format!("{ns}/depth"),
            format!("{ns}/aligned_depth_to_color/image_raw/compressedDepth"),
            format!("{ns}/depth/image_raw/compressedDepth"),
        ]);
        let mask = pick(&[
            format!("{ns}/mask"),
            format!("{ns}/segmentation"),
            format!("{ns}/mask/compressed"),
            format!("{ns}/segmentation/compressed"),
        ]);
        let (Some(color), Some(depth), Some(mask)) = (color, depth, mask) else {
            continue;
        };
        let name = ns.trim_start_matches('/').replace('/', "_");
        out.push(CameraStreams {
            name,
            topics: CameraTopics {
                color,
                depth,
                info: ch.topic.clone(),
                mask,
            },
            info: None,
        });
    }
    out
}

impl Session {
    /// Reads `path` (an .mcap file or a rosbag2 directory) under `profile`.
    pub fn open(path: &Path, profile: &Profile) -> Result<Self, SessionError> {
        let (files, bag_warnings) = mcap_files(path)?;
        let mut s = Session {
            path: path.to_owned(),
            files: files.clone(),
            channels: BTreeMap::new(),
            start: u64::MAX,
            end: 0,
            tf: TfBuffer::default(),
            joints: Vec::new(),
            labels: BTreeMap::new(),
            annotations: Vec::new(),
            task: None,
            cameras: Vec::new(),
            warnings: Vec::new(),
            decoder: Default::default(),
        };
        s.warnings.extend(bag_warnings);
        let mut infos: BTreeMap<String, CameraInfo> = BTreeMap::new();
        for file in &files {
            let map = file_bytes(file).map_err(|source| {
                SessionError::Io(mp_library::IoError {
                    path: file.clone(),
                    source,
                })
            })?;
            if !map.starts_with(b"\x89MCAP0\r\n") {
                return Err(SessionError::NotMcap {
                    path: file.clone(),
                    reason: "it does not start with the MCAP magic bytes".into(),
                });
            }
            // With a summary, chunks are decompressed side by side and only
            // the small messages (everything but images) are kept, in file
            // order; without one (a cut-off recording), a linear scan that
            // keeps what it can read.
            let summary = mcap::Summary::read(&map)
                .ok()
                .flatten()
                .filter(|x| !x.chunk_indexes.is_empty());
            if let Some(summary) = summary {
                let per_chunk: Vec<Result<Vec<Record>, String>> = summary
                    .chunk_indexes
                    .par_iter()
                    .map(|ci| {
                        let mut out = Vec::new();
                        chunk_messages(&map, &summary, ci, |m| out.push(Record::of(m)))?;
                        Ok(out)
                    })
                    .collect();
                for chunk in per_chunk {
                    match chunk {
                        Ok(records) => {
                            for r in &records {
                                s.take(file, profile, &mut infos, r);
                            }
                        }
                        Err(e) => {
                            s.warnings.push(format!(
                                "{}: skipped a damaged chunk ({e}); the other chunks were kept",
                                file.display()
                            ));
                        }
                    }
                }
                continue;
            }
            if map.get(..8) != Some(&b"\x89MCAP0\r\n"[..]) {
                return Err(SessionError::NotMcap {
                    path: file.clone(),
                    reason: "no MCAP magic at the start".into(),
                });
            }
            let (mut kept, mut last): (usize, Option<Nanos>) = (0, None);
            let mut records = Vec::new();
            let scan = linear_messages(&map, |m| {
                kept += 1;
                last = Some(last.map_or(m.log_time, |l| l.max(m.log_time)));
                records.push(Record::of(m));
            });
            for r in &records {
                s.take(file, profile, &mut infos, r);
            }
            if let Err(e) = scan {
                let upto = match last {
                    Some(t) if s.start != u64::MAX => {
                        format!("up to t = {:.3} s", t.saturating_sub(s.start) as f64 * 1e-9)
                    }
                    _ => "none".into(),
                };
                s.warnings.push(format!(
                    "{}: no summary, and reading stopped at a damaged or cut-off record ({e}): kept {kept} messages ({upto}); whatever was recorded after that is lost",
                    file.display()
                ));
            }
        }
        s.tf.finish();
        s.joints.sort_by_key(|j| j.stamp);
        s.annotations.sort_by_key(|a| a.0);
        if s.start == u64::MAX {
            s.start = 0;
        }
        s.cameras = match &profile.cameras {
            Some(map) => map
                .iter()
                .map(|(name, topics)| CameraStreams {
                    name: name.clone(),
                    topics: topics.clone(),
                    info: None,
                })
                .collect(),
            None => discover_cameras(&s.channels),
        };
        for cam in &mut s.cameras {
            cam.info = infos.get(&cam.topics.info).cloned();
            for t in [
                &cam.topics.color,
                &cam.topics.depth,
                &cam.topics.info,
                &cam.topics.mask,
            ] {
                if !s.channels.contains_key(t) {
                    s.warnings.push(format!(
                        "{}: camera '{}': topic {t} is not in the recording",
                        path.display(),
                        cam.name
                    ));
                }
            }
        }
        Ok(s)
    }

    /// Seconds since the first message.
    pub fn rel(&self, t: Nanos) -> f64 {
        t.saturating_sub(self.start) as f64 * 1e-9
    }
}

/// One message as the first pass needs it: images keep no payload.
struct Record {
    topic: String,
    schema: String,
    encoding: String,
    /// The channel's schema, for protobuf messages (their descriptors).
    schema_data: Vec<u8>,
    log_time: Nanos,
    data: Vec<u8>,
}

impl Record {
    fn of(m: &mcap::Message) -> Self {
        let schema = m
            .channel
            .schema
            .as_ref()
            .map(|x| x.name.clone())
            .unwrap_or_default();
        let big = crate::images::is_image_schema(&schema);
        let schema_data = match &m.channel.schema {
            Some(x) if m.channel.message_encoding == "protobuf" && !big => x.data.to_vec(),
            _ => Vec::new(),
        };
        Self {
            topic: m.channel.topic.clone(),
            encoding: m.channel.message_encoding.clone(),
            schema_data,
            log_time: m.log_time,
            data: if big { Vec::new() } else { m.data.to_vec() },
            schema,
        }
    }
}

impl Session {
    /// Takes one message of `file` into the session (channel statistics,
    /// TF, joint states, labels, annotations, task, camera info).
    fn take(&mut self, file: &Path, profile: &Profile, infos: &mut BTreeMap<String, CameraInfo>, r: &Record) {
        let topic = r.topic.clone();
        let schema = r.schema.clone();
        let stamp = r.log_time;
        self.start = self.start.min(stamp);
        self.end = self.end.max(stamp);
        let ch = self.channels.entry(topic.clone()).or_insert_with(|| Channel {
            topic: topic.clone(),
            schema: schema.clone(),
            encoding: r.encoding.clone(),
            count: 0,
            first: stamp,
            last: stamp,
        });
        ch.count += 1;
        ch.first = ch.first.min(stamp);
        ch.last = ch.last.max(stamp);
        if r.encoding != "cdr" {
            self.take_foreign(file, profile, infos, r);
            return;
        }
        let data = &r.data[..];
        let warn = |w: &mut Vec<String>, what: &str, e: &dyn std::fmt::Display| skipped(w, file, r, what, e);
        if same_type(&schema, "tf2_msgs/msg/TFMessage") {
            match messages::tf_message(data) {
                Ok(ts) => self.insert_transforms(file, r, &ts),
                Err(e) => warn(&mut self.warnings, "TFMessage", &e),
            }
        } else if topic == profile.joint_states() && same_type(&schema, "sensor_msgs/msg/JointState") {
            match messages::joint_state(data) {
                Ok(mut j) => {
                    if j.stamp == 0 {
                        j.stamp = stamp;
                    }
                    self.joints.push(j)
                }
                Err(e) => warn(&mut self.warnings, "JointState", &e),
            }
        } else if topic == profile.labels() && same_type(&schema, "vision_msgs/msg/LabelInfo") {
            match messages::label_info(data) {
                Ok(l) => {
                    // One id, two names: keep the first, say so once.
                    for (id, name) in l {
                        match self.labels.get(&id) {
                            None => {
                                self.labels.insert(id, name);
                            }
                            Some(first) if *first != name => {
                                let why = format!(
                                    "{}: {topic}: instance id {id} is named '{first}' and '{name}'; keeping '{first}'",
                                    file.display()
                                );
                                if !self.warnings.contains(&why) {
                                    self.warnings.push(why);
                                }
                            }
                            Some(_) => {}
                        }
                    }
                }
                Err(e) => warn(&mut self.warnings, "LabelInfo", &e),
            }
        } else if topic == profile.keyframes() && same_type(&schema, "std_msgs/msg/String") {
            match messages::string(data) {
                Ok(k) => self.annotations.push((stamp, k.trim().to_lowercase())),
                Err(e) => warn(&mut self.warnings, "String", &e),
            }
        } else if topic == profile.task() && same_type(&schema, "std_msgs/msg/String") {
            match messages::string(data) {
                Ok(t) => self.task = Some(t.trim().to_owned()),
                Err(e) => warn(&mut self.warnings, "String", &e),
            }
        } else if same_type(&schema, "sensor_msgs/msg/CameraInfo") && !infos.contains_key(&topic) {
            match messages::camera_info(data) {
                Ok(i) => {
                    infos.insert(topic.clone(), i);
                }
                Err(e) => warn(&mut self.warnings, "CameraInfo", &e),
            }
        }
    }
}

impl Session {
    /// A message in another encoding than CDR: Foxglove's transforms and
    /// calibrations (protobuf or JSON), and the profile's gripper topic.
    fn take_foreign(
        &mut self,
        file: &Path,
        profile: &Profile,
        infos: &mut BTreeMap<String, CameraInfo>,
        r: &Record,
    ) {
        let gripper = profile.gripper_topic.as_deref() == Some(r.topic.as_str());
        let known = crate::foxglove::is_foxglove(&r.schema) && !crate::images::is_image_schema(&r.schema);
        if !gripper && !known {
            return;
        }
        let what = if r.schema.is_empty() {
            &r.encoding
        } else {
            &r.schema
        };
        let warn = |w: &mut Vec<String>, e: &str| skipped(w, file, r, what, &e);
        let node = match self
            .decoder
            .decode(&r.schema, &r.encoding, &r.schema_data, &r.data)
        {
            Ok(n) => n,
            Err(e) => return warn(&mut self.warnings, &e),
        };
        if gripper {
            let field = profile.gripper_field.as_deref().unwrap_or("position");
            match crate::foxglove::number_at(&node, field) {
                Ok(v) => self.joints.push(JointState {
                    stamp: node.stamp().unwrap_or(r.log_time),
                    names: vec![field.to_owned()],
                    positions: vec![v],
                }),
                Err(e) => warn(&mut self.warnings, &e),
            }
            return;
        }
        match r.schema.as_str() {
            "foxglove.CameraCalibration" => match crate::foxglove::calibration(&node, r.log_time) {
                Ok(i) => {
                    infos.entry(r.topic.clone()).or_insert(i);
                }
                Err(e) => warn(&mut self.warnings, &e),
            },
            _ => match crate::foxglove::transforms(&r.schema, &node, r.log_time) {
                Ok(ts) => self.insert_transforms(file, r, &ts),
                Err(e) => warn(&mut self.warnings, &e),
            },
        }
    }

    /// A message's transforms into the buffer (static when the topic ends
    /// in `tf_static`), each one that is not a pose skipped with a warning.
    fn insert_transforms(&mut self, file: &Path, r: &Record, ts: &[messages::TransformStamped]) {
        let is_static = r.topic.ends_with("tf_static");
        for t in ts {
            if let Err(why) = self.tf.insert(t, is_static) {
                let what = format!("transform {} -> {}", t.parent, t.child);
                skipped(&mut self.warnings, file, r, &what, &why);
            }
        }
    }
}

/// Records a skipped message (the first 50 of a session).
fn skipped(warnings: &mut Vec<String>, file: &Path, r: &Record, what: &str, why: &dyn std::fmt::Display) {
    if warnings.len() < 50 {
        warnings.push(format!(
            "{}: {} at t = {:.3} s: skipped a {what} message ({why})",
            file.display(),
            r.topic,
            r.log_time as f64 * 1e-9
        ));
    }
}

/// Expands glob patterns (for shells that do not, and for quoted
/// patterns); a pattern that matches nothing is kept, so that its error
/// names it.
pub fn expand_inputs(inputs: &[PathBuf]) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for p in inputs {
        let text = p.to_string_lossy();
        let found: Vec<PathBuf> = if text.contains(['*', '?', '[']) {
            glob::glob(&text)
                .map(|g| g.flatten().collect())
                .unwrap_or_default()
        } else {
            Vec::new()
        };
        if found.is_empty() {
            out.push(p.clone());
        } else {
            out.extend(found);
        }
    }
    out
}

/// Calls `f` on every message of one indexed chunk, in order. A chunk
/// stored uncompressed (what `ros2 bag record` writes without a
/// compression preset) is walked in place: a message's payload is only
/// borrowed from the map, so an image the caller skips is never touched.
/// A compressed chunk is decompressed as a stream, bounded by its stated
/// size, and walked the same way: every record length is checked against
/// the bytes that exist (the mcap crate's chunk reader sizes a buffer from
/// a record's length before checking it, and a flipped byte there aborts
/// the process on a petabyte allocation).
pub(crate) fn chunk_messages<'a>(
    map: &'a [u8],
    summary: &'a mcap::Summary,
    ci: &mcap::records::ChunkIndex,
    f: impl FnMut(&mcap::Message<'_>),
) -> Result<(), String> {
    let start = ci.chunk_start_offset as usize;
    let end = start.saturating_add(ci.chunk_length as usize);
    let body = map
        .get(start.saturating_add(9)..end)
        .ok_or("the chunk index points past the end of the file")?;
    let (header, data) = match mcap::parse_record(0x06, body).map_err(|e| e.to_string())? {
        mcap::records::Record::Chunk { header, data } => (header, data),
        _ => return Err("the chunk index does not point at a chunk".into()),
    };
    let std::borrow::Cow::Borrowed(data) = data else {
        return Err("chunk data was not borrowed".into());
    };
    let inflated;
    let records: &[u8] = if header.compression.is_empty() {
        data
    } else {
        inflated = decompress(&header.compression, data, header.uncompressed_size)?;
        &inflated
    };
    // The writer's CRC of the records (0 = none written): a flipped bit in
    // an uncompressed image would otherwise be ingested as it is.
    if header.uncompressed_crc != 0 {
        let crc = crc32fast::hash(records);
        if crc != header.uncompressed_crc {
            return Err(format!(
                "chunk CRC mismatch (recorded {:08x}, computed {crc:08x}): its bytes were damaged",
                header.uncompressed_crc
            ));
        }
    }
    let mut f = f;
    walk_records(records, &mut std::borrow::Cow::Borrowed(summary), false, &mut f)
}

/// A chunk's records, decompressed: at most `size` bytes are produced,
/// however the stream claims otherwise, and fewer is an error.
fn decompress(compression: &str, data: &[u8], size: u64) -> Result<Vec<u8>, String> {
    use std::io::Read;
    let mut out = Vec::new();
    let limit = size.saturating_add(1);
    let read = match compression {
        "zstd" => zstd::stream::read::Decoder::new(data).and_then(|d| d.take(limit).read_to_end(&mut out)),
        "lz4" => lz4::Decoder::new(data).and_then(|d| d.take(limit).read_to_end(&mut out)),
        c => return Err(format!("chunk compression '{c}' is not zstd or lz4")),
    };
    read.map_err(|e| format!("{compression} chunk does not decompress ({e})"))?;
    if out.len() as u64 != size {
        return Err(format!(
            "{compression} chunk decompresses to {} bytes, its header says {size}",
            out.len()
        ));
    }
    Ok(out)
}

/// Calls `f` on every message record of a chunk's records. With `learn`,
/// schema and channel records are added to `summary` as they come (a
/// linear scan, where the file has no summary to hold them).
fn walk_records(
    data: &[u8],
    summary: &mut std::borrow::Cow<'_, mcap::Summary>,
    learn: bool,
    f: &mut impl FnMut(&mcap::Message<'_>),
) -> Result<(), String> {
    let mut pos = 0;
    let le = |b: &[u8]| b.iter().rev().fold(0u64, |acc, x| (acc << 8) | *x as u64);
    while pos < data.len() {
        let head = data.get(pos..pos + 9).ok_or("a record header is cut off")?;
        let len = le(&head[1..9]) as usize;
        let rec = data
            .get(pos + 9..pos.saturating_add(9).saturating_add(len))
            .ok_or("a record is cut off")?;
        pos += 9 + len;
        match head[0] {
            0x03 | 0x04 if learn => learn_record(head[0], rec, summary.to_mut())?,
            0x05 => {
                let fixed = rec.get(..22).ok_or("a message header is cut off")?;
                let id = le(&fixed[0..2]) as u16;
                let channel = summary
                    .channels
                    .get(&id)
                    .ok_or_else(|| format!("a message on unknown channel {id}"))?;
                f(&mcap::Message {
                    channel: channel.clone(),
                    sequence: le(&fixed[2..6]) as u32,
                    log_time: le(&fixed[6..14]),
                    publish_time: le(&fixed[14..22]),
                    data: std::borrow::Cow::Borrowed(&rec[22..]),
                });
            }
            _ => {} // schemas and channels: the summary has them
        }
    }
    Ok(())
}

/// A schema or channel record, into the channel table.
fn learn_record(op: u8, rec: &[u8], summary: &mut mcap::Summary) -> Result<(), String> {
    use std::sync::Arc;
    match mcap::parse_record(op, rec).map_err(|e| e.to_string())? {
        mcap::records::Record::Schema { header, data } => {
            summary.schemas.insert(
                header.id,
                Arc::new(mcap::Schema {
                    id: header.id,
                    name: header.name,
                    encoding: header.encoding,
                    data: std::borrow::Cow::Owned(data.into_owned()),
                }),
            );
        }
        mcap::records::Record::Channel(c) => {
            let schema = summary.schemas.get(&c.schema_id).cloned();
            summary.channels.insert(
                c.id,
                Arc::new(mcap::Channel {
                    id: c.id,
                    topic: c.topic,
                    schema,
                    message_encoding: c.message_encoding,
                    metadata: c.metadata,
                }),
            );
        }
        _ => {}
    }
    Ok(())
}

/// Every message of a file without a summary (cut off, or never
/// finished), by a linear scan of its top-level records: schemas and
/// channels are learnt as they come, chunks are decompressed bounded (see
/// [`chunk_messages`]) and walked. The mcap crate's linear reader is not
/// used: it reserves a chunk's stated size before reading it, and a
/// damaged size aborts the process on a petabyte allocation. Stops with
/// an error at the first damaged or cut-off record; what came before it
/// was given to `f`.
fn linear_messages(map: &[u8], mut f: impl FnMut(&mcap::Message<'_>)) -> Result<(), String> {
    let mut summary = std::borrow::Cow::Owned(mcap::Summary::default());
    let le = |b: &[u8]| b.iter().rev().fold(0u64, |acc, x| (acc << 8) | *x as u64);
    let mut pos = 8;
    while pos < map.len() {
        let head = map.get(pos..pos + 9).ok_or("a record header is cut off")?;
        let len = le(&head[1..9]) as usize;
        let rec = map
            .get(pos + 9..pos.saturating_add(9).saturating_add(len))
            .ok_or("a record is cut off")?;
        pos += 9 + len;
        match head[0] {
            0x02 | 0x0f => break, // the footer, or the data end: the summary section follows
            0x03..=0x05 => {
                let mut framed = head.to_vec();
                framed.extend_from_slice(rec);
                walk_records(&framed, &mut summary, true, &mut f)?;
            }
            0x06 => {
                let (header, data) = match mcap::parse_record(0x06, rec).map_err(|e| e.to_string())? {
                    mcap::records::Record::Chunk { header, data } => (header, data),
                    _ => return Err("a chunk record that does not parse".into()),
                };
                let records = if header.compression.is_empty() {
                    data.into_owned()
                } else {
                    decompress(&header.compression, &data, header.uncompressed_size)?
                };
                if header.uncompressed_crc != 0 && crc32fast::hash(&records) != header.uncompressed_crc {
                    return Err("chunk CRC mismatch: its bytes were damaged".into());
                }
                walk_records(&records, &mut summary, true, &mut f)?;
            }
            _ => {}
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn channels(list: &[(&str, &str)]) -> BTreeMap<String, Channel> {
        list.iter()
            .map(|(t, s)| {
                let ch = Channel {
                    topic: t.to_string(),
                    schema: s.to_string(),
                    encoding: "cdr".into(),
                    count: 1,
                    first: 0,
                    last: 0,
                };
                (t.to_string(), ch)
            })
            .collect()
    }

    /// A file without a summary whose chunk claims a petabyte of records
    /// is an error, not an allocation (fuzzing: the mcap crate's linear
    /// reader reserved the stated size and aborted the process).
    #[test]
    fn a_linear_scan_is_bounded_by_the_bytes_that_exist() {
        let mut body = Vec::new();
        body.extend(0u64.to_le_bytes()); // message start time
        body.extend(0u64.to_le_bytes()); // message end time
        body.extend((1u64 << 50).to_le_bytes()); // uncompressed size
        body.extend(0u32.to_le_bytes()); // crc
        body.extend(4u32.to_le_bytes());
        body.extend(b"zstd");
        body.extend(8u64.to_le_bytes());
        body.extend([0x28, 0xb5, 0x2f, 0xfd, 0, 0, 0, 0]);
        let mut file = b"\x89MCAP0\r\n".to_vec();
        file.push(0x06);
        file.extend((body.len() as u64).to_le_bytes());
        file.extend(body);
        let mut n = 0;
        let e = linear_messages(&file, |_| n += 1).unwrap_err();
        assert!(e.contains("zstd"), "{e}");
        assert_eq!(n, 0);
    }

    /// A record length flipped to petabytes is an error, not an
    /// allocation (the corpus's flip-01 aborted the process through the
    /// mcap crate's chunk reader).
    #[test]
    fn chunk_records_are_bounded_by_the_bytes_that_exist() {
        let summary = mcap::Summary::default();
        let mut rec = vec![0x05u8];
        rec.extend((1u64 << 50).to_le_bytes());
        rec.extend([0u8; 30]);
        let e = walk_records(
            &rec,
            &mut std::borrow::Cow::Borrowed(&summary),
            false,
            &mut |_| {},
        )
        .unwrap_err();
        assert!(e.contains("cut off"), "{e}");
        let packed = zstd::bulk::compress(&rec, 3).expect("zstd");
        assert_eq!(
            decompress("zstd", &packed, rec.len() as u64).expect("inflate"),
            rec
        );
        // A stated size that lies either way is refused, without sizing a
        // buffer from it.
        assert!(
            decompress("zstd", &packed, 1 << 50)
                .unwrap_err()
                .contains("header says")
        );
        assert!(
            decompress("zstd", &packed, 3)
                .unwrap_err()
                .contains("header says")
        );
        assert!(decompress("brotli", &packed, 3).unwrap_err().contains("'brotli'"));
    }

    /// A file that shrinks while it is read (a copy still in progress, a
    /// rotated log) must not kill the process: with the file mapped, this
    /// test dies of SIGBUS.
    #[test]
    fn a_file_that_shrinks_while_read_does_not_kill_the_reader() {
        let path = std::env::temp_dir().join(format!("mp-shrink-{}.mcap", std::process::id()));
        let data: Vec<u8> = (0..1 << 20).map(|i| (i % 251) as u8).collect();
        std::fs::write(&path, &data).expect("write");
        let bytes = file_bytes(&path).expect("open");
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .and_then(|f| f.set_len(0))
            .expect("truncate");
        let sum: u64 = bytes.iter().map(|&b| b as u64).sum();
        assert_eq!(sum, data.iter().map(|&b| b as u64).sum::<u64>());
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn a_bags_metadata_lists_its_files() {
        let yaml = "rosbag2_bagfile_information:\n  files:\n  - path: a_0.mcap\n  relative_file_paths:\n  - a_0.mcap\n  - 'a_1.mcap'\n  ros_distro: humble\n";
        assert_eq!(
            bag_file_list(yaml),
            Some(vec!["a_0.mcap".to_owned(), "a_1.mcap".to_owned()])
        );
        assert_eq!(bag_file_list("rosbag2_bagfile_information:\n  files: []\n"), None);

        let dir = std::env::temp_dir().join(format!("mp-bag-list-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        for f in ["a_0.mcap", "a_1.mcap", "stray.mcap"] {
            std::fs::write(dir.join(f), b"").expect("file");
        }
        std::fs::write(dir.join("metadata.yaml"), yaml).expect("yaml");
        let (files, warnings) = mcap_files(&dir).expect("files");
        assert_eq!(files, vec![dir.join("a_0.mcap"), dir.join("a_1.mcap")]);
        assert!(
            warnings.len() == 1 && warnings[0].contains("stray.mcap"),
            "{warnings:?}"
        );
        std::fs::remove_file(dir.join("metadata.yaml")).expect("rm");
        assert_eq!(mcap_files(&dir).expect("files").0.len(), 3);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn compressed_topics_are_found_and_raw_ones_win() {
        const INFO: &str = "sensor_msgs/msg/CameraInfo";
        const RAW: &str = "sensor_msgs/msg/Image";
        const COMP: &str = "sensor_msgs/msg/CompressedImage";
        let only_compressed = channels(&[
            ("/cam/color/camera_info", INFO),
            ("/cam/color/image_raw/compressed", COMP),
            ("/cam/aligned_depth_to_color/image_raw/compressedDepth", COMP),
            ("/cam/mask/compressed", COMP),
        ]);
        let c = discover_cameras(&only_compressed);
        assert_eq!(c.len(), 1);
        assert_eq!(
            c[0].topics.depth,
            "/cam/aligned_depth_to_color/image_raw/compressedDepth"
        );
        assert_eq!(c[0].topics.mask, "/cam/mask/compressed");
        let mut both = only_compressed.clone();
        both.extend(channels(&[
            ("/cam/color/image_raw", RAW),
            ("/cam/aligned_depth_to_color/image_raw", RAW),
            ("/cam/mask", RAW),
        ]));
        let c = discover_cameras(&both);
        assert_eq!(
            (
                c[0].topics.color.as_str(),
                c[0].topics.depth.as_str(),
                c[0].topics.mask.as_str()
            ),
            (
                "/cam/color/image_raw",
                "/cam/aligned_depth_to_color/image_raw",
                "/cam/mask"
            )
        );
    }
}
