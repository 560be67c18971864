//! Opening a recording: an MCAP file or a rosbag2 directory (see
//! [`McapFile`] for how its bytes are read), read once for the small topics (TF, joint states, labels, annotations,
//! camera intrinsics), with image streams discovered and counted.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::mcap_file::{McapFile, READ_LIMIT, ScanEnd, chunk_messages, linear_messages};

use crate::messages::{self, CameraInfo, JointState, Nanos, same_type};
use crate::profile::{CameraTopics, Profile};
use crate::tf::TfBuffer;

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error("{path}: not an MCAP file or rosbag2 directory ({reason})")]
    NotMcap { path: PathBuf, reason: String },
    #[error("{path}: no .mcap or .db3 file in this directory")]
    EmptyBag { path: PathBuf },
    #[error("{path}: a rosbag2 storage file that cannot be read ({reason})")]
    Sqlite { path: PathBuf, reason: String },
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
    /// The depth camera's own intrinsics and frame, where the depth is
    /// not registered to the colour (`CameraTopics::depth_info`).
    pub depth_info: Option<CameraInfo>,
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
    /// Where no camera was found: per CameraInfo topic, what it lacked
    /// (see [`Session::no_camera`]).
    pub camera_notes: Vec<CameraNote>,
    /// Every image topic's message times (log time), sorted: a uniform
    /// clock over the cameras is planned from them before any pixel is
    /// read (see `crate::lerobot`).
    pub image_stamps: BTreeMap<String, Vec<Nanos>>,
    /// The warnings that say bytes were lost (a damaged chunk skipped, a
    /// scan stopped at a cut): when ingest then fails, they are its cause.
    pub damage: Vec<String>,
    /// Files above this size are read at positions (see [`McapFile`]).
    pub(crate) read_limit: u64,
    /// The MCAP files a sqlite3 bag's `.db3` files were carried over into
    /// (`files` names them), removed with the session.
    _converted: Vec<crate::sqlite_bag::Converted>,
    /// Problems that did not stop reading: bad messages skipped, a cut-off
    /// file read up to the cut, type mismatches.
    pub warnings: Vec<String>,
    /// Protobuf descriptors of the Foxglove channels, decoded once.
    decoder: crate::foxglove::Decoder,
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
        .filter(|p| p.extension().is_some_and(|x| x == "mcap" || x == "db3"))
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

/// What a CameraInfo topic that gave no camera lacked beside it.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraNote {
    pub info: String,
    pub lacks: Lacks,
    /// `<ns>/depth/image_rect_raw` is there: depth in the depth camera's
    /// own frame (realsense-ros without `align_depth.enable`).
    pub unaligned: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Lacks {
    Color,
    Depth,
    Both,
}

/// Camera namespaces from the CameraInfo topics, and their streams by the
/// contract's default names.
#[cfg(test)]
fn discover_cameras(channels: &BTreeMap<String, Channel>) -> Vec<CameraStreams> {
    discover_with_notes(channels).0
}

/// Camera namespaces from the CameraInfo topics and their streams by the
/// contract's default names; and per CameraInfo topic that gave no
/// camera, what it lacked, in the words a user fixes a recording with.
fn discover_with_notes(channels: &BTreeMap<String, Channel>) -> (Vec<CameraStreams>, Vec<CameraNote>) {
    let mut out = Vec::new();
    let mut notes = Vec::new();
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
        // A camera without a mask is still a camera: its points are
        // segmented from geometry (a robot's own bag records none).
        // realsense-ros without `align_depth.enable`: depth in the depth
        // camera's own frame, with that camera's CameraInfo beside it;
        // registered to the colour when decoded.
        let unaligned = match (&color, &depth) {
            (Some(_), None) => ["depth/image_rect_raw", "depth/image_rect_raw/compressedDepth"]
                .iter()
                .map(|t| format!("{ns}/{t}"))
                .find(|t| channels.contains_key(t))
                .zip(Some(format!("{ns}/depth/camera_info")).filter(|i| channels.contains_key(i))),
            _ => None,
        };
        let (depth, depth_info) = match unaligned {
            Some((d, i)) => (Some(d), Some(i)),
            None => (depth, None),
        };
        let (Some(color), Some(depth)) = (color.clone(), depth.clone()) else {
            let lacks = match (&color, &depth) {
                (None, None) => Lacks::Both,
                (None, Some(_)) => Lacks::Color,
                _ => Lacks::Depth,
            };
            // realsense-ros publishes depth in the depth camera's own
            // frame unless asked to align it.
            let unaligned = ["depth/image_rect_raw", "depth/image_rect_raw/compressedDepth"]
                .iter()
                .any(|t| channels.contains_key(&format!("{ns}/{t}")));
            notes.push(CameraNote {
                info: ch.topic.clone(),
                lacks,
                unaligned,
            });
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
                depth_info,
            },
            info: None,
            depth_info: None,
        });
    }
    (out, notes)
}

impl Session {
    /// Reads `path` (an .mcap file or a rosbag2 directory) under `profile`.
    pub fn open(path: &Path, profile: &Profile) -> Result<Self, SessionError> {
        Self::open_reading(path, profile, READ_LIMIT)
    }

    /// [`Session::open`], reading files larger than `read_limit` at
    /// positions rather than whole (tests compare the two ways).
    #[doc(hidden)]
    pub fn open_reading(path: &Path, profile: &Profile, read_limit: u64) -> Result<Self, SessionError> {
        let (listed, bag_warnings) = mcap_files(path)?;
        // A rosbag2 sqlite3 bag (`ros2 bag record`'s default before Iron) is
        // read as the MCAP it carries over into (see `sqlite_bag`).
        let mut converted = Vec::new();
        let mut files = Vec::new();
        let mut sqlite_warnings = Vec::new();
        // `ros2 bag record --compression-mode file|message` (zstd).
        let compression = match std::fs::read_to_string(path.join("metadata.yaml")) {
            Ok(yaml) if path.is_dir() => {
                crate::sqlite_bag::compression(&yaml).map_err(|reason| SessionError::NotMcap {
                    path: path.join("metadata.yaml"),
                    reason,
                })?
            }
            _ => crate::sqlite_bag::Compression::None,
        };
        let failed = |f: &Path| {
            let path = f.to_owned();
            move |reason| SessionError::Sqlite { path, reason }
        };
        for listed_file in listed {
            let mut f = listed_file.clone();
            if crate::sqlite_bag::is_zstd(&f) {
                let c = crate::sqlite_bag::decompressed(&f).map_err(failed(&listed_file))?;
                f = c.0.clone();
                converted.push(c);
            }
            if crate::sqlite_bag::is_sqlite(&f) {
                let c = crate::sqlite_bag::to_temp_mcap(&f, compression).map_err(failed(&listed_file))?;
                sqlite_warnings.extend(c.1.iter().map(|w| format!("{}: {w}", listed_file.display())));
                f = c.0.clone();
                converted.push(c);
            } else if compression == crate::sqlite_bag::Compression::Message {
                return Err(SessionError::NotMcap {
                    path: listed_file,
                    reason: "an MCAP bag with rosbag2's per-message compression, which is not read; `ros2 bag convert` it without compression".into(),
                });
            }
            files.push(f);
        }
        let mut s = Session {
            path: path.to_owned(),
            files: files.clone(),
            _converted: converted,
            channels: BTreeMap::new(),
            start: u64::MAX,
            end: 0,
            tf: TfBuffer::default(),
            joints: Vec::new(),
            labels: BTreeMap::new(),
            annotations: Vec::new(),
            task: None,
            cameras: Vec::new(),
            camera_notes: Vec::new(),
            image_stamps: BTreeMap::new(),
            warnings: Vec::new(),
            decoder: Default::default(),
            damage: Vec::new(),
            read_limit,
        };
        s.warnings.extend(bag_warnings);
        s.warnings.extend(sqlite_warnings);
        let mut infos: BTreeMap<String, CameraInfo> = BTreeMap::new();
        for file in &files {
            let map = McapFile::open(file, read_limit).map_err(|source| {
                SessionError::Io(mp_library::IoError {
                    path: file.clone(),
                    source,
                })
            })?;
            if !map.has_magic() {
                return Err(SessionError::NotMcap {
                    path: file.clone(),
                    reason: "it does not start with the MCAP magic bytes".into(),
                });
            }
            // With a summary, chunks are decompressed side by side and only
            // the small messages (everything but images) are kept, in file
            // order; without one (a cut-off recording), a linear scan that
            // keeps what it can read.
            let summary = map.summary().filter(|x| !x.chunk_indexes.is_empty());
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
                            let w = format!(
                                "{}: skipped a damaged chunk ({e}); the other chunks were kept",
                                file.display()
                            );
                            s.damage.push(w.clone());
                            s.warnings.push(w);
                        }
                    }
                }
                continue;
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
            let cause = match scan {
                Ok(ScanEnd::Complete) => None,
                Ok(ScanEnd::CutAtRecord) => {
                    Some("the file ends between two records, with no summary".to_owned())
                }
                Err(e) => Some(format!("reading stopped at a damaged or cut-off record ({e})")),
            };
            if let Some(cause) = cause {
                let upto = match last {
                    Some(t) if s.start != u64::MAX => {
                        format!("up to t = {:.3} s", t.saturating_sub(s.start) as f64 * 1e-9)
                    }
                    _ => "none".into(),
                };
                let w = format!(
                    "{}: no summary, and {cause}: kept {kept} messages ({upto}); whatever was recorded after that is lost",
                    file.display()
                );
                s.damage.push(w.clone());
                s.warnings.push(w);
            }
        }
        s.tf.finish();
        s.joints.sort_by_key(|j| j.stamp);
        s.annotations.sort_by_key(|a| a.0);
        for stamps in s.image_stamps.values_mut() {
            stamps.sort_unstable();
        }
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
                    depth_info: None,
                })
                .collect(),
            None => {
                let (cameras, notes) = discover_with_notes(&s.channels);
                if cameras.is_empty() {
                    s.camera_notes = notes;
                }
                cameras
            }
        };
        for cam in &mut s.cameras {
            cam.info = infos.get(&cam.topics.info).cloned();
            cam.depth_info = cam.topics.depth_info.as_ref().and_then(|t| infos.get(t)).cloned();
            for t in [
                Some(&cam.topics.color),
                Some(&cam.topics.depth),
                Some(&cam.topics.info),
                cam.topics.mask.as_ref(),
                cam.topics.depth_info.as_ref(),
            ]
            .into_iter()
            .flatten()
            {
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

    /// Why the recording has no camera, where it has none: a camera is a
    /// CameraInfo topic with a colour image and a depth image registered
    /// to it beside it (`docs/recordings.md`), and each CameraInfo topic
    /// found is said with what it lacked.
    pub fn no_camera(&self) -> Option<String> {
        if !self.cameras.is_empty() {
            return None;
        }
        Some(no_camera_reason(&self.camera_notes))
    }

    /// Seconds since the first message.
    pub fn rel(&self, t: Nanos) -> f64 {
        t.saturating_sub(self.start) as f64 * 1e-9
    }
}

/// The reason [`Session::no_camera`] gives for what each CameraInfo topic
/// lacked.
fn no_camera_reason(notes: &[CameraNote]) -> String {
    if notes.is_empty() {
        return "no camera: no sensor_msgs/msg/CameraInfo topic (a camera is a CameraInfo topic with a colour image and a depth image registered to it; a --profile can name them)".to_owned();
    }
    let mut parts = Vec::new();
    for lacks in [Lacks::Depth, Lacks::Color, Lacks::Both] {
        let infos: Vec<&str> = notes
            .iter()
            .filter(|n| n.lacks == lacks)
            .map(|n| n.info.as_str())
            .collect();
        if infos.is_empty() {
            continue;
        }
        let what = match lacks {
            Lacks::Depth => {
                "no depth registered to the colour image (<ns>/aligned_depth_to_color/image_raw or <ns>/depth/image_raw)"
            }
            Lacks::Color => "no colour image (<ns>/color/image_raw or <ns>/image_raw)",
            Lacks::Both => {
                "no colour image and no depth (<ns>/color/image_raw, <ns>/aligned_depth_to_color/image_raw)"
            }
        };
        parts.push(format!("{what} beside {}", infos.join(", ")));
    }
    let mut why = format!("no camera: {}", parts.join("; "));
    if notes.iter().any(|n| n.unaligned) {
        why.push_str(
            "; <ns>/depth/image_rect_raw is depth in the depth camera's own frame, read only with that camera's CameraInfo (<ns>/depth/camera_info) to register it by (realsense-ros: record depth/camera_info too, or launch with align_depth.enable:=true)",
        );
    }
    why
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
        if crate::images::is_image_schema(&schema) {
            self.image_stamps.entry(topic.clone()).or_default().push(stamp);
        }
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

    /// realsense-ros without `align_depth.enable` records depth in the
    /// depth camera's frame (`depth/image_rect_raw`). With that camera's
    /// CameraInfo beside it, it is a camera whose depth is registered when
    /// decoded; without, no camera, and the reason names the CameraInfo
    /// topic, what it lacked and how to record it. The aligned topic wins
    /// where both are there.
    #[test]
    fn unaligned_depth_is_taken_with_its_camera_info_and_named_without() {
        const INFO: &str = "sensor_msgs/msg/CameraInfo";
        const RAW: &str = "sensor_msgs/msg/Image";
        let bare = channels(&[
            ("/camera/camera/color/camera_info", INFO),
            ("/camera/camera/color/image_raw", RAW),
            ("/camera/camera/depth/image_rect_raw", RAW),
        ]);
        let (cams, notes) = discover_with_notes(&bare);
        assert!(cams.is_empty());
        let color = notes
            .iter()
            .find(|n| n.info == "/camera/camera/color/camera_info")
            .expect("a note");
        assert_eq!((color.lacks, color.unaligned), (Lacks::Depth, true));
        let why = no_camera_reason(&notes);
        assert!(
            why.contains("beside /camera/camera/color/camera_info")
                && why.contains("/depth/camera_info")
                && why.contains("align_depth.enable:=true"),
            "{why}"
        );
        let mut with_info = bare.clone();
        with_info.extend(channels(&[("/camera/camera/depth/camera_info", INFO)]));
        let (cams, _) = discover_with_notes(&with_info);
        assert_eq!(cams.len(), 1, "{cams:?}");
        assert_eq!(cams[0].topics.depth, "/camera/camera/depth/image_rect_raw");
        assert_eq!(
            cams[0].topics.depth_info.as_deref(),
            Some("/camera/camera/depth/camera_info")
        );
        let mut aligned = with_info.clone();
        aligned.extend(channels(&[(
            "/camera/camera/aligned_depth_to_color/image_raw",
            RAW,
        )]));
        let (cams, _) = discover_with_notes(&aligned);
        assert_eq!(cams.len(), 1);
        assert_eq!(
            cams[0].topics.depth,
            "/camera/camera/aligned_depth_to_color/image_raw"
        );
        assert_eq!(cams[0].topics.depth_info, None);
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
        assert_eq!(c[0].topics.mask.as_deref(), Some("/cam/mask/compressed"));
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
                c[0].topics.mask.as_deref()
            ),
            (
                "/cam/color/image_raw",
                "/cam/aligned_depth_to_color/image_raw",
                Some("/cam/mask")
            )
        );
    }
}
