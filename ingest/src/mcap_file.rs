//! One MCAP file, read at the level of its records: the summary, indexed
//! chunks, and a linear scan for files without a summary.
//!
//! Every length the file states is checked against the bytes that exist
//! before anything is sized by it: fuzzing found the mcap crate's readers
//! reserving a chunk's or record's stated size (a flipped byte there
//! aborted the process on a petabyte allocation), so the walks over
//! records are ours; the crate parses one record's fields at a time.
//!
//! The file is never memory-mapped. A mapped file that shrinks while it is
//! read (a copy still in progress, a rotated bag) raises SIGBUS and kills
//! the process, library lock and batch with it. Files up to
//! [`READ_LIMIT`] are read into memory once; larger ones are read at
//! positions, a chunk at a time, so a file that shrinks is an I/O error
//! naming it ("shorter than its records say"), never a signal.

use std::borrow::Cow;
use std::io::Read;
use std::path::Path;
use std::sync::Arc;

/// The MCAP magic that opens (and closes) every file.
pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Files up to this size (1 GiB) are read into memory; larger ones are
/// read at positions.
pub const READ_LIMIT: u64 = 1 << 30;

/// The largest uncompressed chunk read (1 GiB).
pub const MAX_CHUNK: u64 = 1 << 30;

/// A recording file's bytes, in memory or read where they are needed.
pub enum McapFile {
    Memory(Vec<u8>),
    Positioned { file: std::fs::File, len: u64 },
}

impl McapFile {
    /// Opens `path`: read whole up to `limit` bytes, else read at positions.
    pub fn open(path: &Path, limit: u64) -> std::io::Result<Self> {
        let f = std::fs::File::open(path)?;
        let len = f.metadata()?.len();
        if len <= limit {
            let mut v = Vec::with_capacity(len as usize);
            (&f).take(limit).read_to_end(&mut v)?;
            return Ok(McapFile::Memory(v));
        }
        Ok(McapFile::Positioned { file: f, len })
    }

    /// The file's length when it was opened.
    pub fn len(&self) -> u64 {
        match self {
            McapFile::Memory(v) => v.len() as u64,
            McapFile::Positioned { len, .. } => *len,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes `[at, at + n)`: borrowed from memory or read from the file.
    /// A range past the end is an error, checked before any buffer is
    /// sized, and so is a file that has shrunk since it was opened.
    pub fn read_at(&self, at: u64, n: u64) -> Result<Cow<'_, [u8]>, String> {
        let end = at.checked_add(n).filter(|&e| e <= self.len()).ok_or_else(|| {
            format!(
                "{n} bytes at offset {at} lie past the end of the file ({} bytes)",
                self.len()
            )
        })?;
        match self {
            McapFile::Memory(v) => Ok(Cow::Borrowed(&v[at as usize..end as usize])),
            McapFile::Positioned { file, .. } => {
                use std::os::unix::fs::FileExt;
                let mut buf = vec![0; n as usize];
                file.read_exact_at(&mut buf, at).map_err(|e| {
                    format!(
                        "reading {n} bytes at offset {at}: {e} (the file is shorter than its records say: did it change while it was read?)"
                    )
                })?;
                Ok(Cow::Owned(buf))
            }
        }
    }

    /// Whether the file opens with the MCAP magic.
    pub fn has_magic(&self) -> bool {
        self.read_at(0, 8).is_ok_and(|m| &m[..] == MAGIC)
    }

    /// The summary section (schemas, channels, chunk indexes), or `None`
    /// when the file has none that can be read (cut off, never finished,
    /// damaged): the caller then scans it linearly.
    pub fn summary(&self) -> Option<mcap::Summary> {
        if let McapFile::Memory(v) = self {
            return mcap::Summary::read(v).ok().flatten();
        }
        // Footer: opcode, length 20, summary start, summary offset start,
        // CRC, then the closing magic.
        let len = self.len();
        let tail = self.read_at(len.checked_sub(37)?, 37).ok()?;
        if tail[0] != 0x02 || le(&tail[1..9]) != 20 || &tail[29..] != MAGIC {
            return None;
        }
        let start = le(&tail[9..17]);
        if start == 0 || start < 8 {
            return None;
        }
        let section = self.read_at(start, (len - 37).checked_sub(start)?).ok()?;
        let mut summary = mcap::Summary::default();
        for rec in records(&section) {
            let (op, body) = rec.ok()?;
            match op {
                0x03 | 0x04 => learn_record(op, body, &mut summary).ok()?,
                0x08 => match mcap::parse_record(op, body).ok()? {
                    mcap::records::Record::ChunkIndex(ci) => summary.chunk_indexes.push(ci),
                    _ => return None,
                },
                _ => {}
            }
        }
        Some(summary)
    }

    /// Feeds the file's bytes to `h`, a block at a time.
    pub fn hash_into(path: &Path, h: &mut xxhash_rust::xxh3::Xxh3) -> std::io::Result<()> {
        let mut f = std::fs::File::open(path)?;
        let mut buf = vec![0; 1 << 20];
        loop {
            match f.read(&mut buf) {
                Ok(0) => return Ok(()),
                Ok(n) => h.update(&buf[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }
}

/// A little-endian integer of up to eight bytes.
fn le(b: &[u8]) -> u64 {
    b.iter().rev().fold(0u64, |acc, x| (acc << 8) | *x as u64)
}

/// The records of a run of bytes (a chunk's records, the summary
/// section): opcode and body, each length checked against what is left.
/// The first cut-off record ends the walk with an error.
fn records(data: &[u8]) -> impl Iterator<Item = Result<(u8, &[u8]), String>> {
    let mut pos = 0usize;
    std::iter::from_fn(move || {
        if pos >= data.len() {
            return None;
        }
        let Some(head) = data.get(pos..pos + 9) else {
            pos = data.len();
            return Some(Err("a record header is cut off".into()));
        };
        let len = le(&head[1..9]) as usize;
        let Some(body) = data.get(pos + 9..pos.saturating_add(9).saturating_add(len)) else {
            pos = data.len();
            return Some(Err("a record is cut off".into()));
        };
        pos += 9 + len;
        Some(Ok((head[0], body)))
    })
}

/// Calls `f` on every message of one indexed chunk, in order. A chunk
/// stored uncompressed (what `ros2 bag record` writes without a
/// compression preset) is walked in place: in memory, a message's payload
/// is only borrowed, so an image the caller skips is never copied. A
/// compressed chunk is decompressed as a stream, bounded by its stated
/// size, and walked the same way.
pub(crate) fn chunk_messages(
    file: &McapFile,
    summary: &mcap::Summary,
    ci: &mcap::records::ChunkIndex,
    f: impl FnMut(&mcap::Message<'_>),
) -> Result<(), String> {
    let n = ci
        .chunk_length
        .checked_sub(9)
        .ok_or("the chunk index gives a chunk shorter than its header")?;
    let body = file
        .read_at(ci.chunk_start_offset.saturating_add(9), n)
        .map_err(|e| format!("the chunk index points past the end of the file ({e})"))?;
    let (header, data) = match mcap::parse_record(0x06, &body).map_err(|e| e.to_string())? {
        mcap::records::Record::Chunk { header, data } => (header, data),
        _ => return Err("the chunk index does not point at a chunk".into()),
    };
    let mut f = f;
    walk_chunk(&header, &data, &mut Cow::Borrowed(summary), false, &mut f)
}

/// A chunk's records, decompressed if they are and checked against the
/// writer's CRC (0 = none written: a flipped bit in an uncompressed image
/// would otherwise be ingested as it is), then walked.
fn walk_chunk(
    header: &mcap::records::ChunkHeader,
    data: &[u8],
    summary: &mut Cow<'_, mcap::Summary>,
    learn: bool,
    f: &mut impl FnMut(&mcap::Message<'_>),
) -> Result<(), String> {
    let inflated;
    let records: &[u8] = if header.compression.is_empty() {
        data
    } else {
        inflated = decompress(&header.compression, data, header.uncompressed_size)?;
        &inflated
    };
    if header.uncompressed_crc != 0 {
        let crc = crc32fast::hash(records);
        if crc != header.uncompressed_crc {
            return Err(format!(
                "chunk CRC mismatch (recorded {:08x}, computed {crc:08x}): its bytes were damaged",
                header.uncompressed_crc
            ));
        }
    }
    walk_records(records, summary, learn, f)
}

/// A chunk's records, decompressed: at most `size` bytes are produced,
/// however the stream claims otherwise, and fewer is an error.
fn decompress(compression: &str, data: &[u8], size: u64) -> Result<Vec<u8>, String> {
    // A stated size is also a claim: a few kilobytes of zstd can expand to
    // gigabytes. Writers chunk at megabytes (rosbag2 and the mcap CLI
    // default to 768 KiB-8 MiB; one chunk holds at least one message, so a
    // raw 4K frame makes 25 MB), so a gigabyte is damage, not a recording.
    if size > MAX_CHUNK {
        return Err(format!(
            "{compression} chunk claims {size} bytes uncompressed, more than the {MAX_CHUNK} a chunk may hold here"
        ));
    }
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
    summary: &mut Cow<'_, mcap::Summary>,
    learn: bool,
    f: &mut impl FnMut(&mcap::Message<'_>),
) -> Result<(), String> {
    for rec in records(data) {
        let (op, body) = rec?;
        match op {
            0x03 | 0x04 if learn => learn_record(op, body, summary.to_mut())?,
            0x05 => message(body, summary, f)?,
            _ => {} // schemas and channels: the summary has them
        }
    }
    Ok(())
}

/// One message record, given to `f` with its channel.
fn message(
    body: &[u8],
    summary: &mcap::Summary,
    f: &mut impl FnMut(&mcap::Message<'_>),
) -> Result<(), String> {
    let fixed = body.get(..22).ok_or("a message header is cut off")?;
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
        data: Cow::Borrowed(&body[22..]),
    });
    Ok(())
}

/// A schema or channel record, into the channel table.
fn learn_record(op: u8, rec: &[u8], summary: &mut mcap::Summary) -> Result<(), String> {
    match mcap::parse_record(op, rec).map_err(|e| e.to_string())? {
        mcap::records::Record::Schema { header, data } => {
            summary.schemas.insert(
                header.id,
                Arc::new(mcap::Schema {
                    id: header.id,
                    name: header.name,
                    encoding: header.encoding,
                    data: Cow::Owned(data.into_owned()),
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

/// How a linear scan ended.
#[derive(Debug, PartialEq)]
pub enum ScanEnd {
    /// At the data end or footer: the file was complete.
    Complete,
    /// At the end of the bytes, between records: the writer stopped there
    /// (a crash, a cut copy), so whatever followed is lost.
    CutAtRecord,
}

/// Every message of a file without a summary (cut off, or never
/// finished), by a linear scan of its top-level records: schemas and
/// channels are learnt as they come, chunks are decompressed bounded and
/// walked. Stops with an error at the first damaged or cut-off record;
/// what came before it was given to `f`.
pub(crate) fn linear_messages(
    file: &McapFile,
    mut f: impl FnMut(&mcap::Message<'_>),
) -> Result<ScanEnd, String> {
    let mut summary: Cow<mcap::Summary> = Cow::Owned(mcap::Summary::default());
    let mut pos = 8u64;
    while pos < file.len() {
        let head = file
            .read_at(pos, 9.min(file.len() - pos))
            .map_err(|e| format!("a record header is cut off ({e})"))?;
        let [op, ..] = head[..] else {
            return Err("a record header is cut off".into());
        };
        if head.len() < 9 {
            return Err("a record header is cut off".into());
        }
        let len = le(&head[1..9]);
        let body = file
            .read_at(pos + 9, len)
            .map_err(|e| format!("a record is cut off ({e})"))?;
        pos += 9 + len;
        match op {
            0x02 | 0x0f => return Ok(ScanEnd::Complete), // the footer, or the data end: the summary section follows
            0x03 | 0x04 => learn_record(op, &body, summary.to_mut())?,
            0x05 => message(&body, &summary, &mut f)?,
            0x06 => {
                let (header, data) = match mcap::parse_record(0x06, &body).map_err(|e| e.to_string())? {
                    mcap::records::Record::Chunk { header, data } => (header, data),
                    _ => return Err("a chunk record that does not parse".into()),
                };
                walk_chunk(&header, &data, &mut summary, true, &mut f)?;
            }
            _ => {}
        }
    }
    Ok(ScanEnd::CutAtRecord)
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let mut file = MAGIC.to_vec();
        file.push(0x06);
        file.extend((body.len() as u64).to_le_bytes());
        file.extend(body);
        let mut n = 0;
        let e = linear_messages(&McapFile::Memory(file.clone()), |_| n += 1).unwrap_err();
        assert!(e.contains("zstd"), "{e}");
        assert_eq!(n, 0);
        // A record whose length runs past the end is an error; one that
        // ends where the bytes end is a cut at a record boundary.
        file.truncate(8);
        assert_eq!(
            linear_messages(&McapFile::Memory(file.clone()), |_| {}),
            Ok(ScanEnd::CutAtRecord)
        );
        file.push(0x01);
        file.extend((1u64 << 40).to_le_bytes());
        let e = linear_messages(&McapFile::Memory(file), |_| {}).unwrap_err();
        assert!(e.contains("cut off"), "{e}");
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
        let e = walk_records(&rec, &mut Cow::Borrowed(&summary), false, &mut |_| {}).unwrap_err();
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
                .contains("claims")
        );
        assert!(
            decompress("zstd", &packed, MAX_CHUNK)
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
    /// test dies of SIGBUS. Read whole, its bytes are what was opened; read
    /// at positions, the missing bytes are an error naming the cause.
    #[test]
    fn a_file_that_shrinks_while_read_is_an_error_not_a_signal() {
        let path = std::env::temp_dir().join(format!("mp-shrink-{}.mcap", std::process::id()));
        let data: Vec<u8> = (0..1 << 20).map(|i| (i % 251) as u8).collect();
        std::fs::write(&path, &data).expect("write");
        let whole = McapFile::open(&path, READ_LIMIT).expect("open");
        let positioned = McapFile::open(&path, 0).expect("open");
        assert!(matches!(positioned, McapFile::Positioned { .. }));
        assert_eq!(positioned.read_at(1000, 10).expect("read")[..], data[1000..1010]);
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .and_then(|f| f.set_len(100))
            .expect("truncate");
        assert_eq!(
            whole.read_at(0, data.len() as u64).expect("in memory")[..],
            data[..]
        );
        let e = positioned.read_at(1000, 10).unwrap_err();
        assert!(e.contains("change while it was read"), "{e}");
        assert!(
            positioned
                .read_at(0, 1 << 40)
                .unwrap_err()
                .contains("past the end")
        );
        let _ = std::fs::remove_file(&path);
    }
}
