//! Writing a session as MCAP, the way `ros2 bag record` does: one channel
//! per topic, `ros2msg` schemas, `cdr` message encoding, header stamps as
//! log and publish times. Optionally as a rosbag2 directory (the .mcap plus
//! a `metadata.yaml`).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::ros::{Stamp, schema};

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error(transparent)]
    Io(#[from] mp_library::IoError),
    #[error("{path}: {source}")]
    Mcap {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    #[error("no ros2msg schema for message type {0}")]
    UnknownType(String),
}

struct Topic {
    channel: u16,
    type_name: String,
    count: u64,
}

/// An MCAP file being written.
pub struct Recording {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: BTreeMap<String, u16>,
    topics: BTreeMap<String, Topic>,
    sequence: u32,
    first: Option<Stamp>,
    last: Stamp,
}

impl Recording {
    /// `compressed`: zstd chunks (the mcap crate's default), or none, as
    /// `ros2 bag record` writes without a compression preset.
    pub fn create(path: &Path, compressed: bool) -> Result<Self, RecordingError> {
        let io = |source| {
            RecordingError::Io(mp_library::IoError {
                path: path.to_owned(),
                source,
            })
        };
        let file = File::create(path).map_err(io)?;
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library("matchpolicy mp-datasets")
            .compression(compressed.then_some(mcap::Compression::Zstd))
            .create(BufWriter::new(file))
            .map_err(|source| RecordingError::Mcap {
                path: path.to_owned(),
                source,
            })?;
        Ok(Self {
            path: path.to_owned(),
            writer,
            schemas: BTreeMap::new(),
            topics: BTreeMap::new(),
            sequence: 0,
            first: None,
            last: Stamp(0),
        })
    }

    fn mcap_err(&self, source: mcap::McapError) -> RecordingError {
        RecordingError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// Writes one CDR payload on `topic` (created on first use).
    pub fn write(
        &mut self,
        topic: &str,
        type_name: &str,
        stamp: Stamp,
        payload: &[u8],
    ) -> Result<(), RecordingError> {
        if !self.topics.contains_key(topic) {
            let text = schema(type_name).ok_or_else(|| RecordingError::UnknownType(type_name.into()))?;
            self.add_topic(topic, type_name, "ros2msg", text.as_bytes(), "cdr")?;
        }
        self.write_message(topic, stamp, payload)
    }

    /// Writes one payload on `topic` in another encoding than CDR (Foxglove
    /// protobuf, JSON); the channel is created on first use with this
    /// schema.
    pub fn write_encoded(
        &mut self,
        topic: &str,
        (schema_name, schema_encoding, schema_data): (&str, &str, &[u8]),
        message_encoding: &str,
        stamp: Stamp,
        payload: &[u8],
    ) -> Result<(), RecordingError> {
        if !self.topics.contains_key(topic) {
            self.add_topic(topic, schema_name, schema_encoding, schema_data, message_encoding)?;
        }
        self.write_message(topic, stamp, payload)
    }

    fn add_topic(
        &mut self,
        topic: &str,
        type_name: &str,
        schema_encoding: &str,
        schema_data: &[u8],
        message_encoding: &str,
    ) -> Result<(), RecordingError> {
        let schema_id = match self.schemas.get(type_name) {
            Some(id) => *id,
            None => {
                let id = self
                    .writer
                    .add_schema(type_name, schema_encoding, schema_data)
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(type_name.to_owned(), id);
                id
            }
        };
        let channel = self
            .writer
            .add_channel(schema_id, topic, message_encoding, &BTreeMap::new())
            .map_err(|e| self.mcap_err(e))?;
        self.topics.insert(
            topic.to_owned(),
            Topic {
                channel,
                type_name: type_name.to_owned(),
                count: 0,
            },
        );
        Ok(())
    }

    fn write_message(&mut self, topic: &str, stamp: Stamp, payload: &[u8]) -> Result<(), RecordingError> {
        let t = self.topics.get_mut(topic).expect("inserted above");
        t.count += 1;
        let header = mcap::records::MessageHeader {
            channel_id: t.channel,
            sequence: self.sequence,
            log_time: stamp.0,
            publish_time: stamp.0,
        };
        self.sequence += 1;
        self.first = Some(self.first.map_or(stamp, |f| f.min(stamp)));
        self.last = self.last.max(stamp);
        self.writer
            .write_to_known_channel(&header, payload)
            .map_err(|e| self.mcap_err(e))
    }

    /// Finishes the file (summary and indexes). With `rosbag2`, also writes
    /// the `metadata.yaml` that rosbag2 and `rosbags` expect beside it.
    pub fn finish(mut self, rosbag2: bool) -> Result<(), RecordingError> {
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        if rosbag2 {
            let dir = self.path.parent().unwrap_or(Path::new("."));
            let file_name = self
                .path
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_default();
            let first = self.first.unwrap_or(Stamp(0));
            let total: u64 = self.topics.values().map(|t| t.count).sum();
            let mut y = String::new();
            y += "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n";
            y += &format!("  duration:\n    nanoseconds: {}\n", self.last.0 - first.0);
            y += &format!("  starting_time:\n    nanoseconds_since_epoch: {}\n", first.0);
            y += &format!("  message_count: {total}\n  topics_with_message_count:\n");
            for (name, t) in &self.topics {
                y += &format!(
                    "    - topic_metadata:\n        name: {name}\n        type: {}\n        serialization_format: cdr\n        offered_qos_profiles: \"\"\n      message_count: {}\n",
                    t.type_name, t.count
                );
            }
            y += &format!(
                "  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n    - {file_name}\n  files:\n    - path: {file_name}\n      starting_time:\n        nanoseconds_since_epoch: {}\n      duration:\n        nanoseconds: {}\n      message_count: {total}\n",
                first.0,
                self.last.0 - first.0
            );
            let meta = dir.join("metadata.yaml");
            std::fs::write(&meta, y)
                .map_err(|source| RecordingError::Io(mp_library::IoError { path: meta, source }))?;
        }
        Ok(())
    }
}

/// Copies the recording at `src` to `dst` message by message, each payload
/// through `edit(topic, log time, payload)`; channels, schemas, encodings and times
/// are kept. What tests use to damage one stream of a sound session (a
/// colour topic's jpeg cut short, a depth topic's png replaced) while the
/// rest stays as recorded.
pub fn rewrite(
    src: &Path,
    dst: &Path,
    mut edit: impl FnMut(&str, Stamp, &[u8]) -> Vec<u8>,
) -> Result<(), RecordingError> {
    let bytes = std::fs::read(src).map_err(|source| {
        RecordingError::Io(mp_library::IoError {
            path: src.to_owned(),
            source,
        })
    })?;
    let read_err = |source| RecordingError::Mcap {
        path: src.to_owned(),
        source,
    };
    let mut out = Recording::create(dst, true)?;
    for msg in mcap::MessageStream::new(&bytes).map_err(read_err)? {
        let msg = msg.map_err(read_err)?;
        let topic = msg.channel.topic.as_str();
        if !out.topics.contains_key(topic) {
            let (name, encoding, data) = msg
                .channel
                .schema
                .as_ref()
                .map(|s| (s.name.as_str(), s.encoding.as_str(), &s.data[..]))
                .unwrap_or(("", "", &[]));
            out.add_topic(topic, name, encoding, data, &msg.channel.message_encoding)?;
        }
        let payload = edit(topic, Stamp(msg.log_time), &msg.data);
        out.write_message(topic, Stamp(msg.log_time), &payload)?;
    }
    out.finish(false)
}
