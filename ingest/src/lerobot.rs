//! Recorded sessions as a LeRobot v3.0 dataset, keyframes included, so
//! learned baselines (ACT, Diffusion Policy, π0) train on the same demos
//! that Match Policy uses.
//!
//! - [`clock`]: every stream onto one uniform clock, at or before each
//!   tick, a gap a named error.
//! - `meta`: info.json, stats.json, the tasks and episodes tables.
//! - [`stats`]: the per-episode and dataset statistics LeRobot normalises
//!   with.
//!
//! One session is one episode. Its rows stream out a row group at a time
//! (images are read, encoded and dropped block by block), into one data
//! file per episode: an episode that fails half-way is its file removed,
//! and the rest of the dataset is untouched. Everything is written under a
//! staging directory beside the output and renamed into place at the end,
//! so a crash or a failed batch never leaves a half-written dataset.

pub mod clock;
mod meta;
pub mod stats;

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BinaryBuilder, FixedSizeListBuilder, Float32Builder, Int64Builder, RecordBatch,
    StructArray,
};
use arrow::datatypes::{DataType, Field, Schema};
use mp_library::Pose;
use nalgebra::UnitQuaternion;
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;
use rayon::prelude::*;
use serde_json::{Value, json};

use crate::keyframes::{KeyframeError, keyframes, opening};
use crate::mcap_file::{McapFile, chunk_messages, linear_messages};
use crate::messages::Nanos;
use crate::perception::Payload;
use crate::session::SessionError;
use crate::{Phase, Profile, Session};
use clock::{Clock, ClockError, Stream};
use meta::{dir_size, write_episodes, write_json, write_tasks};
use stats::{Numbers, Pixels, Summary};

/// The layout version `lerobot` reads (0.4 and later).
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk directory, as LeRobot sets it.
pub const CHUNKS_SIZE: usize = 1000;
/// Frames per row group: a few seconds of images, the most held at once.
const ROWS_PER_GROUP: usize = 32;
/// Recordings larger than this are read at positions, chunk by chunk, so
/// memory stays flat however long a session is.
const READ_LIMIT: u64 = 64 << 20;
/// The frame phases, by the code `keyframe.phase` holds.
pub const PHASES: [&str; 4] = ["approach", "pick", "preplace", "place"];
/// `observation.state` and `action`: the TCP in the world frame, its
/// orientation as a unit quaternion (x, y, z, w; the sign kept continuous
/// over an episode), and the finger opening in metres.
pub const STATE_NAMES: [&str; 8] = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"];
const POSE_NAMES: [&str; 7] = ["x", "y", "z", "qx", "qy", "qz", "qw"];

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error("{path}: {source}")]
    Keyframes {
        path: PathBuf,
        #[source]
        source: KeyframeError,
    },
    #[error("{path}: {source}")]
    Clock {
        path: PathBuf,
        #[source]
        source: ClockError,
    },
    /// A stream whose message could not be read or used.
    #[error("{path}: {topic}: {cause}")]
    Stream {
        path: PathBuf,
        topic: String,
        cause: String,
    },
    /// The episode does not fit the dataset the earlier ones started.
    #[error("{path}: {cause}")]
    Mismatch { path: PathBuf, cause: String },
    #[error("{path}: writing Parquet: {message}")]
    Parquet { path: PathBuf, message: String },
    #[error("{path} exists; pass --force to replace it")]
    Exists { path: PathBuf },
    #[error("no episode was exported, so no dataset was written to {path}")]
    Empty { path: PathBuf },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ExportError + '_ {
    move |source| {
        ExportError::Io(mp_library::IoError {
            path: path.to_owned(),
            source,
        })
    }
}

fn parquet_error(path: &Path) -> impl FnOnce(parquet::errors::ParquetError) -> ExportError + '_ {
    move |e| ExportError::Parquet {
        path: path.to_owned(),
        message: e.to_string(),
    }
}

/// How sessions become a dataset.
#[derive(Clone, Debug, Default)]
pub struct Options {
    /// Frames per second; without it, the first session's slowest camera.
    pub fps: Option<u32>,
    /// The task string, overriding each recording's.
    pub task: Option<String>,
    /// `robot_type` in `info.json`.
    pub robot_type: Option<String>,
}

/// What one exported session gave.
#[derive(Clone, Debug)]
pub struct Episode {
    pub index: usize,
    pub frames: usize,
    pub fps: u32,
    pub cameras: Vec<String>,
    pub steps: usize,
    /// The stalest message taken at any tick, seconds.
    pub worst_delay: f64,
    /// Bytes of the recording read.
    pub input_bytes: u64,
}

/// The whole dataset, once written.
#[derive(Clone, Debug)]
pub struct Written {
    pub path: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub bytes: u64,
}

/// A camera as the dataset knows it: its feature key and image size.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Camera {
    name: String,
    height: usize,
    width: usize,
}

/// The numeric features, in the order of the data files' columns.
const NUMERIC: [(&str, usize, bool); 10] = [
    ("observation.state", 8, false),
    ("action", 8, false),
    ("keyframe.phase", 1, true),
    ("keyframe.next_pose", 7, false),
    ("keyframe.is_keyframe", 1, true),
    ("timestamp", 1, false),
    ("frame_index", 1, true),
    ("episode_index", 1, true),
    ("index", 1, true),
    ("task_index", 1, true),
];

/// One feature's statistics in the making.
#[derive(Clone, Debug, Default)]
struct Stats {
    numbers: Vec<Numbers>,
    pixels: Vec<Pixels>,
}

impl Stats {
    fn new(cameras: usize) -> Self {
        Self {
            numbers: NUMERIC.iter().map(|f| Numbers::new(f.1)).collect(),
            pixels: vec![Pixels::default(); cameras],
        }
    }

    fn extend(&mut self, other: &Stats) {
        for (a, b) in self.numbers.iter_mut().zip(&other.numbers) {
            a.extend(b);
        }
        for (a, b) in self.pixels.iter_mut().zip(&other.pixels) {
            a.extend(b);
        }
    }

    /// Per feature key: its summary, whether it is an integer, an image.
    fn summaries(&self, cameras: &[Camera]) -> Vec<(String, Summary, bool, bool)> {
        let mut out: Vec<_> = NUMERIC
            .iter()
            .zip(&self.numbers)
            .map(|(f, n)| (f.0.to_owned(), n.summary(), f.2, false))
            .collect();
        for (c, p) in cameras.iter().zip(&self.pixels) {
            out.push((image_key(&c.name), p.summary(), false, true));
        }
        out
    }
}

fn image_key(camera: &str) -> String {
    format!("observation.images.{camera}")
}

/// An episode's row in `meta/episodes`.
pub(crate) struct EpisodeRow {
    index: usize,
    task: String,
    length: usize,
    from: usize,
    file: usize,
    stats: Stats,
}

/// A dataset being written: episodes go in one by one, [`Exporter::finish`]
/// writes the metadata and puts the dataset in place.
pub struct Exporter {
    out: PathBuf,
    staging: PathBuf,
    options: Options,
    fps: Option<u32>,
    cameras: Option<Vec<Camera>>,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRow>,
    frames: usize,
    finished: bool,
}

impl Exporter {
    /// Starts a dataset at `out`, which must not exist unless `force`
    /// (then it is replaced, at the end, only if the new one is written).
    pub fn create(out: &Path, force: bool, options: Options) -> Result<Self, ExportError> {
        if out.exists() && !force {
            return Err(ExportError::Exists { path: out.to_owned() });
        }
        let name = out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "dataset".into());
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(io(&parent))?;
        let staging = parent.join(format!(".{name}.partial-{}", std::process::id()));
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(io(&staging))?;
        }
        for dir in ["meta/episodes/chunk-000", "data"] {
            let d = staging.join(dir);
            std::fs::create_dir_all(&d).map_err(io(&d))?;
        }
        Ok(Self {
            out: out.to_owned(),
            staging,
            fps: options.fps,
            options,
            cameras: None,
            tasks: Vec::new(),
            episodes: Vec::new(),
            frames: 0,
            finished: false,
        })
    }

    /// Episodes exported so far.
    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Exports the session at `input` as the next episode. On an error
    /// nothing of it stays in the dataset. `progress(done, frames)` is
    /// called after each row group.
    pub fn add(
        &mut self,
        input: &Path,
        profile: &Profile,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Episode, ExportError> {
        let session = Session::open_reading(input, profile, READ_LIMIT)?;
        let plan = self.plan(input, &session, profile)?;
        let index = self.episodes.len();
        let path = self.data_path(index);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io(dir))?;
        }
        let partial = path.with_extension("parquet.partial");
        let written = self.write_frames(input, &session, &plan, index, &partial, progress);
        let (stats, cameras) = match written {
            Ok(w) => w,
            Err(e) => {
                let _ = std::fs::remove_file(&partial);
                return Err(e);
            }
        };
        std::fs::rename(&partial, &path).map_err(io(&path))?;
        if self.cameras.is_none() {
            self.cameras = Some(cameras);
        }
        self.fps = Some(plan.clock.fps);
        if !self.tasks.contains(&plan.task) {
            self.tasks.push(plan.task.clone());
        }
        let frames = plan.clock.frames;
        self.episodes.push(EpisodeRow {
            index,
            task: plan.task.clone(),
            length: frames,
            from: self.frames,
            file: index,
            stats,
        });
        self.frames += frames;
        let input_bytes = session
            .files
            .iter()
            .filter_map(|f| std::fs::metadata(f).ok())
            .map(|m| m.len())
            .sum();
        Ok(Episode {
            index,
            frames,
            fps: plan.clock.fps,
            cameras: plan.cameras.iter().map(|c| c.0.clone()).collect(),
            steps: plan.steps,
            worst_delay: plan.clock.worst_delay,
            input_bytes,
        })
    }

    fn data_path(&self, file: usize) -> PathBuf {
        self.staging.join(format!(
            "data/chunk-{:03}/file-{:03}.parquet",
            file / CHUNKS_SIZE,
            file % CHUNKS_SIZE
        ))
    }

    /// Everything about an episode that needs no pixels: the clock, the
    /// states, the keyframe features. Timing problems are found here,
    /// before a byte is written.
    fn plan(&self, input: &Path, session: &Session, profile: &Profile) -> Result<Plan, ExportError> {
        let kf_error = |source| ExportError::Keyframes {
            path: input.to_owned(),
            source,
        };
        let mut cameras: Vec<(String, String)> = session
            .cameras
            .iter()
            .map(|c| (c.name.clone(), c.topics.color.clone()))
            .collect();
        cameras.sort();
        if cameras.is_empty() {
            return Err(ExportError::Mismatch {
                path: input.to_owned(),
                cause: "no camera found (a CameraInfo topic with colour, depth and mask beside it; a profile can name them)".into(),
            });
        }
        if let Some(known) = &self.cameras {
            let names: Vec<&str> = cameras.iter().map(|c| c.0.as_str()).collect();
            let want: Vec<&str> = known.iter().map(|c| c.name.as_str()).collect();
            if names != want {
                return Err(ExportError::Mismatch {
                    path: input.to_owned(),
                    cause: format!(
                        "its cameras are {} but the dataset's are {}: export them separately",
                        names.join(", "),
                        want.join(", ")
                    ),
                });
            }
        }
        let open = opening(session, profile).map_err(kf_error)?;
        let (steps, _) = keyframes(session, profile).map_err(kf_error)?;
        let fps = match self.fps {
            Some(f) => f,
            None => {
                let slowest = cameras
                    .iter()
                    .filter_map(|c| session.image_stamps.get(&c.1).and_then(|s| clock::rate(s)))
                    .fold(f64::INFINITY, f64::min);
                if slowest.is_finite() {
                    slowest.round().max(1.0) as u32
                } else {
                    1
                }
            }
        };
        let joint_topic = profile
            .gripper_topic
            .clone()
            .unwrap_or_else(|| profile.joint_states().to_owned());
        let joint_stamps: Vec<Nanos> = open.iter().map(|o| o.0).collect();
        let empty = Vec::new();
        let mut streams: Vec<Stream> = cameras
            .iter()
            .map(|c| Stream {
                name: c.1.clone(),
                stamps: session.image_stamps.get(&c.1).unwrap_or(&empty),
            })
            .collect();
        streams.push(Stream {
            name: joint_topic.clone(),
            stamps: &joint_stamps,
        });
        let clock = clock::plan(&streams, fps, session.start).map_err(|source| ExportError::Clock {
            path: input.to_owned(),
            source,
        })?;
        let gripper_taken = &clock.taken[cameras.len()];

        let mut states: Vec<[f64; 8]> = Vec::with_capacity(clock.frames);
        let mut prev: Option<UnitQuaternion<f64>> = None;
        for (k, &g) in gripper_taken.iter().enumerate() {
            let t = clock.tick(k);
            let pose = session
                .tf
                .lookup(profile.world(), profile.gripper(), t)
                .map_err(|e| ExportError::Stream {
                    path: input.to_owned(),
                    topic: format!("tf {} -> {}", profile.world(), profile.gripper()),
                    cause: format!("the TCP at t = {:.3} s (frame {k}): {e}", session.rel(t)),
                })?;
            let q = continuous(pose.rotation, prev);
            prev = Some(q);
            let p = pose.translation.vector;
            let c = q.coords;
            states.push([p.x, p.y, p.z, c.x, c.y, c.z, c.w, open[g].1]);
        }
        let mut marks: Vec<Mark> = Vec::new();
        for (s, step) in steps.iter().enumerate() {
            for kf in [&step.pick, &step.preplace, &step.place] {
                marks.push(Mark {
                    frame: clock.nearest(kf.time),
                    phase: kf.phase,
                    pose: kf.tcp,
                    more_steps: s + 1 < steps.len(),
                });
            }
        }
        let task = self
            .options
            .task
            .clone()
            .or_else(|| session.task.clone())
            .unwrap_or_else(|| {
                input
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default()
            });
        Ok(Plan {
            clock,
            cameras,
            states,
            marks,
            steps: steps.len(),
            task,
        })
    }

    /// Streams the episode's rows into `partial`, a row group at a time.
    fn write_frames(
        &self,
        input: &Path,
        session: &Session,
        plan: &Plan,
        episode: usize,
        partial: &Path,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<(Stats, Vec<Camera>), ExportError> {
        let task_index = self
            .tasks
            .iter()
            .position(|t| *t == plan.task)
            .unwrap_or(self.tasks.len());
        let schema = Arc::new(data_schema(&plan.cameras));
        let file = File::create(partial).map_err(io(partial))?;
        let props = WriterProperties::builder()
            .set_compression(parquet::basic::Compression::SNAPPY)
            .set_max_row_group_row_count(Some(ROWS_PER_GROUP))
            .build();
        let mut writer =
            ArrowWriter::try_new(file, schema.clone(), Some(props)).map_err(parquet_error(partial))?;
        let mut stats = Stats::new(plan.cameras.len());
        let mut sizes: Vec<Option<(usize, usize)>> = match &self.cameras {
            Some(known) => known.iter().map(|c| Some((c.height, c.width))).collect(),
            None => vec![None; plan.cameras.len()],
        };
        let frames = plan.clock.frames;
        let mut files = Vec::new();
        for f in &session.files {
            let map = McapFile::open(f, session.read_limit).map_err(io(f))?;
            let summary = map.summary().filter(|s| !s.chunk_indexes.is_empty());
            files.push((map, summary));
        }
        let mut start = 0;
        while start < frames {
            let end = (start + ROWS_PER_GROUP).min(frames);
            let images = read_images(input, session, &files, plan, start..end)?;
            let mut columns: Vec<ArrayRef> = Vec::new();
            let numeric = numeric_rows(plan, start..end, episode, self.frames, task_index);
            for (acc, rows) in stats.numbers.iter_mut().zip(&numeric) {
                for r in rows {
                    acc.push(r);
                }
            }
            // Column order: state, action, the images, then the rest.
            let mut numeric_cols = NUMERIC
                .iter()
                .zip(numeric)
                .map(|(f, rows)| numeric_column(f.1, f.2, &rows));
            columns.extend(numeric_cols.by_ref().take(2));
            for (c, cam) in images.iter().enumerate() {
                let mut bytes = BinaryBuilder::new();
                for shot in cam {
                    let size = (shot.height, shot.width);
                    match sizes[c] {
                        Some(known) if known != size => {
                            return Err(ExportError::Mismatch {
                                path: input.to_owned(),
                                cause: format!(
                                    "{}: images are {}x{} here, {}x{} in the dataset",
                                    plan.cameras[c].1, size.1, size.0, known.1, known.0
                                ),
                            });
                        }
                        _ => sizes[c] = Some(size),
                    }
                    bytes.append_value(&shot.png);
                    stats.pixels[c].extend(&shot.pixels);
                }
                columns.push(image_column(bytes));
            }
            columns.extend(numeric_cols);
            let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|e| ExportError::Parquet {
                path: partial.to_owned(),
                message: e.to_string(),
            })?;
            writer.write(&batch).map_err(parquet_error(partial))?;
            writer.flush().map_err(parquet_error(partial))?;
            progress(end, frames);
            start = end;
        }
        let file = writer.into_inner().map_err(parquet_error(partial))?;
        file.sync_all().map_err(io(partial))?;
        let cameras = plan
            .cameras
            .iter()
            .zip(sizes)
            .map(|((name, _), s)| {
                let (height, width) = s.unwrap_or((0, 0));
                Camera {
                    name: name.clone(),
                    height,
                    width,
                }
            })
            .collect();
        Ok((stats, cameras))
    }

    /// Writes the metadata and moves the dataset to its place (replacing
    /// an old one only now, when the new one is whole).
    pub fn finish(mut self) -> Result<Written, ExportError> {
        if self.episodes.is_empty() {
            return Err(ExportError::Empty {
                path: self.out.clone(),
            });
        }
        let cameras = self.cameras.clone().unwrap_or_default();
        let fps = self.fps.unwrap_or(1);
        let meta = self.staging.join("meta");
        write_json(&meta.join("info.json"), &self.info(&cameras, fps))?;
        let mut total = Stats::new(cameras.len());
        for e in &self.episodes {
            total.extend(&e.stats);
        }
        let mut stats = serde_json::Map::new();
        for (key, s, int, image) in total.summaries(&cameras) {
            stats.insert(key, s.to_json(int, image));
        }
        write_json(&meta.join("stats.json"), &Value::Object(stats))?;
        write_tasks(&meta.join("tasks.parquet"), &self.tasks)?;
        write_episodes(
            &meta.join("episodes/chunk-000/file-000.parquet"),
            &self.episodes,
            &cameras,
        )?;
        let bytes = dir_size(&self.staging);
        if self.out.exists() {
            let old = self.staging.with_extension("old");
            std::fs::rename(&self.out, &old).map_err(io(&self.out))?;
            std::fs::rename(&self.staging, &self.out).map_err(io(&self.out))?;
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(&self.staging, &self.out).map_err(io(&self.out))?;
        }
        self.finished = true;
        Ok(Written {
            path: self.out.clone(),
            episodes: self.episodes.len(),
            frames: self.frames,
            bytes,
        })
    }

    fn info(&self, cameras: &[Camera], fps: u32) -> Value {
        let mut features = serde_json::Map::new();
        let vector =
            |dtype: &str, names: &[&str]| json!({"dtype": dtype, "shape": [names.len()], "names": names});
        let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
        features.insert("observation.state".into(), vector("float32", &STATE_NAMES));
        features.insert("action".into(), vector("float32", &STATE_NAMES));
        for c in cameras {
            features.insert(
                image_key(&c.name),
                json!({"dtype": "image", "shape": [c.height, c.width, 3], "names": ["height", "width", "channels"]}),
            );
        }
        features.insert(
            "keyframe.phase".into(),
            json!({"dtype": "int64", "shape": [1], "names": PHASES}),
        );
        features.insert("keyframe.next_pose".into(), vector("float32", &POSE_NAMES));
        features.insert("keyframe.is_keyframe".into(), scalar("int64"));
        features.insert("timestamp".into(), scalar("float32"));
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(k.into(), scalar("int64"));
        }
        json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.options.robot_type,
            "total_episodes": self.episodes.len(),
            "total_frames": self.frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": fps,
            "splits": {"train": format!("0:{}", self.episodes.len())},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": null,
            "features": features,
        })
    }
}

impl Drop for Exporter {
    /// An exporter dropped unfinished (an error, a panic) takes its staging
    /// directory with it.
    fn drop(&mut self) {
        if !self.finished {
            let _ = std::fs::remove_dir_all(&self.staging);
        }
    }
}

/// An episode's frames before any pixel is read.
struct Plan {
    clock: Clock,
    /// (name, colour topic), sorted by name.
    cameras: Vec<(String, String)>,
    states: Vec<[f64; 8]>,
    marks: Vec<Mark>,
    steps: usize,
    task: String,
}

/// A keyframe on the clock.
struct Mark {
    frame: usize,
    phase: Phase,
    pose: Pose,
    /// Another step follows this one.
    more_steps: bool,
}

impl Plan {
    /// The phase code of frame `k`: the last keyframe reached, except that
    /// after a place with another step ahead the robot is approaching.
    fn phase(&self, k: usize) -> i64 {
        match self.marks.iter().rposition(|m| m.frame <= k) {
            None => 0,
            Some(j) => match self.marks[j].phase {
                Phase::Pick => 1,
                Phase::Preplace => 2,
                Phase::Place if self.marks[j].more_steps => 0,
                Phase::Place => 3,
            },
        }
    }

    /// The TCP pose of the next keyframe after frame `k` (the last one's
    /// after it).
    fn next_pose(&self, k: usize) -> [f64; 7] {
        let m = self.marks.iter().find(|m| m.frame > k).or(self.marks.last());
        m.map_or([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], |m| {
            let p = m.pose.translation.vector;
            let q = continuous(m.pose.rotation, None).coords;
            [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
        })
    }
}

/// `q` or `-q` (the same rotation), whichever is nearer `prev`; without
/// one, the one with `w >= 0`.
fn continuous(q: UnitQuaternion<f64>, prev: Option<UnitQuaternion<f64>>) -> UnitQuaternion<f64> {
    let flip = match prev {
        Some(p) => q.coords.dot(&p.coords) < 0.0,
        None => q.w < 0.0,
    };
    if flip {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        q
    }
}

/// Every numeric feature's rows for frames `ks`, in [`NUMERIC`]'s order.
fn numeric_rows(
    plan: &Plan,
    ks: std::ops::Range<usize>,
    episode: usize,
    first_index: usize,
    task_index: usize,
) -> Vec<Vec<Vec<f64>>> {
    let last = plan.states.len().saturating_sub(1);
    let mut out = vec![Vec::with_capacity(ks.len()); NUMERIC.len()];
    for k in ks {
        let rows: [Vec<f64>; 10] = [
            plan.states[k].to_vec(),
            // The action is the next frame's state (the last frame holds).
            plan.states[(k + 1).min(last)].to_vec(),
            vec![plan.phase(k) as f64],
            plan.next_pose(k).to_vec(),
            vec![f64::from(u8::from(plan.marks.iter().any(|m| m.frame == k)))],
            vec![plan.clock.timestamp(k)],
            vec![k as f64],
            vec![episode as f64],
            vec![(first_index + k) as f64],
            vec![task_index as f64],
        ];
        for (o, r) in out.iter_mut().zip(rows) {
            o.push(r);
        }
    }
    out
}

fn numeric_column(dims: usize, integer: bool, rows: &[Vec<f64>]) -> ArrayRef {
    if dims == 1 {
        if integer {
            let mut b = Int64Builder::with_capacity(rows.len());
            for r in rows {
                b.append_value(r[0] as i64);
            }
            return Arc::new(b.finish());
        }
        let mut b = Float32Builder::with_capacity(rows.len());
        for r in rows {
            b.append_value(r[0] as f32);
        }
        return Arc::new(b.finish());
    }
    let mut b = FixedSizeListBuilder::new(Float32Builder::new(), dims as i32)
        .with_field(Arc::new(Field::new("element", DataType::Float32, true)));
    for r in rows {
        for x in r {
            b.values().append_value(*x as f32);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

fn image_type() -> DataType {
    DataType::Struct(
        vec![
            Field::new("bytes", DataType::Binary, true),
            Field::new("path", DataType::Utf8, true),
        ]
        .into(),
    )
}

/// An `image` feature as the Hugging Face `Image` type stores it.
fn image_column(mut bytes: BinaryBuilder) -> ArrayRef {
    let bytes = bytes.finish();
    let n = bytes.len();
    let paths = arrow::array::new_null_array(&DataType::Utf8, n);
    let DataType::Struct(fields) = image_type() else {
        unreachable!("image_type is a struct")
    };
    Arc::new(StructArray::new(fields, vec![Arc::new(bytes), paths], None))
}

fn data_schema(cameras: &[(String, String)]) -> Schema {
    let field = |name: &str, dims: usize, integer: bool| {
        let t = match (dims, integer) {
            (1, true) => DataType::Int64,
            (1, false) => DataType::Float32,
            _ => DataType::FixedSizeList(
                Arc::new(Field::new("element", DataType::Float32, true)),
                dims as i32,
            ),
        };
        Field::new(name, t, true)
    };
    let mut fields: Vec<Field> = NUMERIC[..2].iter().map(|f| field(f.0, f.1, f.2)).collect();
    for (name, _) in cameras {
        fields.push(Field::new(image_key(name), image_type(), true));
    }
    fields.extend(NUMERIC[2..].iter().map(|f| field(f.0, f.1, f.2)));
    Schema::new(fields)
}

/// One camera's frame, encoded.
struct Shot {
    png: Vec<u8>,
    height: usize,
    width: usize,
    pixels: Pixels,
}

/// Per camera, per frame of `ks`: the colour image the clock took, decoded
/// and encoded as PNG (frames side by side, in order).
fn read_images(
    input: &Path,
    session: &Session,
    files: &[(McapFile, Option<mcap::Summary>)],
    plan: &Plan,
    ks: std::ops::Range<usize>,
) -> Result<Vec<Vec<Shot>>, ExportError> {
    // The messages wanted, by topic and log time.
    let mut wanted: BTreeMap<String, BTreeMap<Nanos, Option<Payload>>> = BTreeMap::new();
    let (mut lo, mut hi) = (Nanos::MAX, 0);
    for (c, (_, topic)) in plan.cameras.iter().enumerate() {
        let stamps = session.image_stamps.get(topic).map_or(&[][..], Vec::as_slice);
        for k in ks.clone() {
            if let Some(&t) = plan.clock.taken[c].get(k).and_then(|&i| stamps.get(i)) {
                wanted.entry(topic.clone()).or_default().insert(t, None);
                lo = lo.min(t);
                hi = hi.max(t);
            }
        }
    }
    let mut damage = Vec::new();
    for (map, summary) in files {
        let mut take = |m: &mcap::Message| {
            if let Some(slot) = wanted
                .get_mut(m.channel.topic.as_str())
                .and_then(|w| w.get_mut(&m.log_time))
                && slot.is_none()
            {
                *slot = Some(Payload::of(m));
            }
        };
        match summary {
            Some(summary) => {
                for ci in &summary.chunk_indexes {
                    if ci.message_start_time <= hi
                        && ci.message_end_time >= lo
                        && let Err(e) = chunk_messages(map, summary, ci, &mut take)
                    {
                        damage.push(e);
                    }
                }
            }
            None => {
                if let Err(e) = linear_messages(map, &mut take) {
                    damage.push(e);
                }
            }
        }
    }
    let jobs: Vec<(usize, usize)> = (0..plan.cameras.len())
        .flat_map(|c| ks.clone().map(move |k| (c, k)))
        .collect();
    let shots: Vec<Result<Shot, ExportError>> = jobs
        .par_iter()
        .map(|&(c, k)| {
            let topic = &plan.cameras[c].1;
            let fail = |cause: String| ExportError::Stream {
                path: input.to_owned(),
                topic: topic.clone(),
                cause,
            };
            let stamps = session.image_stamps.get(topic).map_or(&[][..], Vec::as_slice);
            let t = plan.clock.taken[c].get(k).and_then(|&i| stamps.get(i)).copied();
            let payload = t.and_then(|t| wanted.get(topic).and_then(|w| w.get(&t)).and_then(Option::as_ref));
            let Some(payload) = payload else {
                let why = damage
                    .first()
                    .map_or("it is not in the recording".to_owned(), |d| {
                        format!("it was lost to a damaged chunk ({d})")
                    });
                return Err(fail(format!(
                    "the image for frame {k} (t = {:.3} s) could not be read: {why}",
                    session.rel(t.unwrap_or(0))
                )));
            };
            let raster = payload
                .parse()
                .and_then(|m| crate::images::rgb(&m))
                .map_err(|e| {
                    fail(format!(
                        "frame {k} (t = {:.3} s): {e}",
                        session.rel(payload.log_time)
                    ))
                })?;
            encode(&raster).map_err(|e| fail(format!("frame {k}: PNG encoding: {e}")))
        })
        .collect();
    let mut out: Vec<Vec<Shot>> = (0..plan.cameras.len())
        .map(|_| Vec::with_capacity(ks.len()))
        .collect();
    for (&(c, _), shot) in jobs.iter().zip(shots) {
        out[c].push(shot?);
    }
    Ok(out)
}

/// PNG at the fastest setting: the images are stored once and read many
/// times, but an export should not be held up by the encoder.
fn encode(raster: &crate::images::Raster<[u8; 3]>) -> Result<Shot, image::ImageError> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let flat: Vec<u8> = raster.pixels.iter().flatten().copied().collect();
    let mut png = Vec::with_capacity(flat.len() / 2);
    PngEncoder::new_with_quality(&mut png, CompressionType::Fast, FilterType::Sub).write_image(
        &flat,
        raster.width as u32,
        raster.height as u32,
        image::ExtendedColorType::Rgb8,
    )?;
    let mut pixels = Pixels::default();
    pixels.push(&raster.pixels);
    Ok(Shot {
        png,
        height: raster.height,
        width: raster.width,
        pixels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, Vector3};

    fn plan(marks: &[(usize, Phase, bool)]) -> Plan {
        Plan {
            clock: Clock {
                start: 0,
                fps: 5,
                frames: 40,
                taken: Vec::new(),
                worst_delay: 0.0,
            },
            cameras: Vec::new(),
            states: Vec::new(),
            marks: marks
                .iter()
                .map(|&(frame, phase, more_steps)| Mark {
                    frame,
                    phase,
                    pose: Pose::from_parts(
                        Translation3::new(frame as f64, 0.0, 0.0),
                        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 3.0),
                    ),
                    more_steps,
                })
                .collect(),
            steps: 2,
            task: String::new(),
        }
    }

    #[test]
    fn a_frame_is_in_the_phase_of_the_last_keyframe_reached_and_points_at_the_next() {
        let p = plan(&[
            (5, Phase::Pick, true),
            (10, Phase::Preplace, true),
            (15, Phase::Place, true),
            (25, Phase::Pick, false),
            (30, Phase::Preplace, false),
            (35, Phase::Place, false),
        ]);
        let phases: Vec<i64> = [0, 4, 5, 9, 10, 15, 20, 25, 30, 35, 39]
            .iter()
            .map(|&k| p.phase(k))
            .collect();
        // Approach, pick at its frame, preplace, place; then approaching
        // the second step's pick (another step follows), and place at the end.
        assert_eq!(phases, vec![0, 0, 1, 1, 2, 0, 0, 1, 2, 3, 3]);
        // The next keyframe's pose: the pick's before it, the preplace's
        // from the pick on, the last keyframe's after the end.
        assert_eq!(p.next_pose(4)[0], 5.0);
        assert_eq!(p.next_pose(5)[0], 10.0);
        assert_eq!(p.next_pose(16)[0], 25.0);
        assert_eq!(p.next_pose(39)[0], 35.0);
        // Orientation as x, y, z, w with w >= 0.
        let q = p.next_pose(0);
        assert!(q[6] >= 0.0 && ((q[3..7].iter().map(|x| x * x).sum::<f64>()) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_quaternion_keeps_its_sign_along_an_episode() {
        let a = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 3.1);
        let b = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -3.1);
        let first = continuous(a, None);
        assert!(first.w >= 0.0);
        // b is the same turn give or take 0.08 rad, stored with the other sign.
        let next = continuous(b, Some(first));
        assert!(next.coords.dot(&first.coords) > 0.99);
        assert!(next.angle_to(&b) < 1e-12);
    }
}
