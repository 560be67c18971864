//! rosbag2's sqlite3 storage, read as the MCAP it would have been.
//!
//! `ros2 bag record` wrote `.db3` files by default up to Humble, the
//! distribution most robots still run, so a user's bag is as often SQLite
//! as MCAP. Its messages are the same CDR bytes under the same topic
//! types; only the container differs. So a `.db3` file is carried over,
//! message by message and in time order, into a temporary MCAP file
//! (removed when the session is dropped), and everything after reads it as
//! any other recording: one reader, one set of checks, and a bag of many
//! gigabytes read a chunk at a time as an MCAP one is. The bag is opened
//! read-only and never written.

use std::collections::BTreeMap;
use std::io::{Cursor, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use rusqlite::{Connection, OpenFlags};

/// The 16 bytes every SQLite 3 database starts with.
pub const MAGIC: &[u8] = b"SQLite format 3\0";

/// A zstd frame's first four bytes.
const ZSTD_MAGIC: [u8; 4] = [0x28, 0xB5, 0x2F, 0xFD];

/// The largest message a message-compressed bag's payload is decompressed
/// to (1 GiB, as [`crate::mcap_file::MAX_CHUNK`] bounds a chunk).
const MAX_MESSAGE: u64 = 1 << 30;

/// How `ros2 bag record --compression-mode` compressed a bag (its
/// `metadata.yaml`'s `compression_mode`; zstd, the one format rosbag2
/// ships).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Compression {
    #[default]
    None,
    /// Each storage file zstd-compressed whole (`bag_0.db3.zstd`).
    File,
    /// Each message's payload zstd-compressed inside the storage file.
    Message,
}

/// The compression a rosbag2 `metadata.yaml` states; an error for a
/// format other than zstd.
pub fn compression(yaml: &str) -> Result<Compression, String> {
    let value = |key: &str| {
        yaml.lines()
            .find_map(|l| l.trim().strip_prefix(key))
            .map(|v| {
                v.trim()
                    .trim_matches(|c| c == '"' || c == '\'')
                    .to_ascii_lowercase()
            })
            .unwrap_or_default()
    };
    let (mode, format) = (value("compression_mode:"), value("compression_format:"));
    let mode = match mode.as_str() {
        "" | "none" => return Ok(Compression::None),
        "file" => Compression::File,
        "message" => Compression::Message,
        other => {
            return Err(format!(
                "compression_mode '{other}' is not rosbag2's (file or message)"
            ));
        }
    };
    if format != "zstd" {
        return Err(format!(
            "compression_format '{format}': only rosbag2's zstd is read"
        ));
    }
    Ok(mode)
}

/// Whether `path` starts as a zstd frame does.
pub fn is_zstd(path: &Path) -> bool {
    starts_with(path, &ZSTD_MAGIC)
}

/// Whether the file at `path` begins with `magic`.
fn starts_with(path: &Path, magic: &[u8]) -> bool {
    head(path, magic.len()).is_some_and(|h| h == magic)
}

/// The file's first `n` bytes; `None` for a file shorter than that or
/// one that cannot be read.
fn head(path: &Path, n: usize) -> Option<Vec<u8>> {
    use std::io::Read;
    let mut bytes = vec![0u8; n];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut bytes))
        .ok()
        .map(|()| bytes)
}

/// A file-compressed bag's storage file (`bag_0.db3.zstd`,
/// `bag_0.mcap.zstd`) decompressed into a new temporary file.
pub fn decompressed(path: &Path) -> Result<Converted, String> {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("bag");
    let out = temp_path(stem, "");
    let mut file = std::fs::File::create(&out).map_err(|e| format!("cannot write {}: {e}", out.display()))?;
    let converted = Converted(out, Vec::new());
    let input = std::fs::File::open(path).map_err(|e| e.to_string())?;
    zstd::stream::copy_decode(input, &mut file).map_err(|e| format!("its zstd compression: {e}"))?;
    Ok(converted)
}

/// A new path in the system's temporary directory, unique to this
/// process and call.
fn temp_path(stem: &str, extension: &str) -> PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    std::env::temp_dir().join(format!(
        "matchpolicy-{}-{}-{stem}{extension}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ))
}

/// Whether `path` starts as an SQLite database does.
pub fn is_sqlite(path: &Path) -> bool {
    starts_with(path, MAGIC)
}

/// The bag opened for reading, with nothing written beside it where that
/// can be helped. A database in WAL mode (rosbag2's `resilient` storage
/// preset) makes SQLite create `-wal` and `-shm` files next to it even to
/// read it, which fails where the reader cannot write: a shared dataset, a
/// read-only mount. Without a journal beside it (none, or one emptied by a
/// checkpoint), every message is in the database itself, so it is opened
/// immutable, which needs neither. With one (a bag still being recorded,
/// or one whose recorder died), the journal holds messages the database
/// does not, and SQLite reads a journal only through its `-shm` index,
/// which takes a directory it may write. The journal is looked for beside
/// the file SQLite opens, a symlinked bag's target (git-annex, DVC). A
/// recorder that starts on the bag between that look and the read is not
/// seen; a bag is read once recorded.
fn open_read_only(path: &Path) -> Result<Connection, String> {
    let flags = OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX;
    let path = &std::fs::canonicalize(path).unwrap_or_else(|_| path.to_owned());
    let journal = beside(path, "-wal");
    // A WAL file's header alone is 32 bytes: shorter, it holds no frame.
    let journaled = std::fs::metadata(&journal).is_ok_and(|m| m.len() >= 32);
    if in_wal_mode(path)
        && !journaled
        && let Some(uri) = immutable_uri(path)
    {
        return Connection::open_with_flags(uri, flags | OpenFlags::SQLITE_OPEN_URI)
            .map_err(|e| e.to_string());
    }
    let db = Connection::open_with_flags(path, flags).map_err(|e| e.to_string())?;
    if let Err(e) = db.query_row("SELECT count(*) FROM sqlite_master", [], |r| r.get::<_, i64>(0)) {
        let unwritable = matches!(
            e.sqlite_error_code(),
            Some(rusqlite::ErrorCode::ReadOnly | rusqlite::ErrorCode::CannotOpen)
        );
        if journaled && unwritable {
            return Err(format!(
                "{e}; its WAL journal {} holds messages not yet in it, which SQLite reads only where it \
                 may write beside the bag: copy the bag's directory somewhere writable",
                journal.display()
            ));
        }
        return Err(e.to_string());
    }
    Ok(db)
}

/// The query of every message in time order (stamp, then id), that SQLite
/// answers without sorting the messages themselves. rosbag2's timestamp
/// index (its entries carry the id) gives the order as it is. A bag
/// without one (another writer's, or an older rosbag2's) gets one for the
/// read, of stamps and ids only, in SQLite's temporary database (the bag
/// itself is read-only), instead of a sort that would copy every payload
/// through SQLite's temporary files: a bag of many gigabytes twice over.
fn in_time_order(db: &Connection) -> Result<&'static str, String> {
    let indexed: i64 = db
        .query_row(
            "SELECT count(*) FROM pragma_index_list('messages') AS l, pragma_index_info(l.name) AS i \
             WHERE l.partial = 0 AND i.seqno = 0 AND i.name = 'timestamp'",
            [],
            |r| r.get(0),
        )
        .map_err(|e| e.to_string())?;
    if indexed > 0 {
        return Ok("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id");
    }
    db.execute_batch(
        "CREATE TEMP TABLE mp_order AS SELECT id, timestamp FROM messages;
         CREATE INDEX temp.mp_order_time ON mp_order (timestamp, id);",
    )
    .map_err(|e| format!("ordering the bag's messages by time: {e}"))?;
    // CROSS JOIN keeps the ordered table outside, so each message is
    // looked up by its id in that order.
    Ok(
        "SELECT m.topic_id, m.timestamp, m.data FROM mp_order AS o CROSS JOIN messages AS m \
        ON m.id = o.id ORDER BY o.timestamp, o.id",
    )
}

/// `path` with `suffix` appended to its file name (SQLite's side files).
fn beside(path: &Path, suffix: &str) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(suffix);
    PathBuf::from(name)
}

/// Whether the database's header says WAL mode (its read and write
/// format versions, bytes 18 and 19, are 2).
fn in_wal_mode(path: &Path) -> bool {
    head(path, 20).is_some_and(|h| h.starts_with(MAGIC) && h[18..20] == [2, 2])
}

/// An SQLite URI that opens `path` read-only and immutable (no locks, no
/// side files): `file://` and the absolute path, its bytes beyond the
/// unreserved ones percent-encoded; `None` for a path that is neither
/// Unix bytes nor UTF-8.
fn immutable_uri(path: &Path) -> Option<String> {
    let path = std::path::absolute(path).ok()?;
    #[cfg(unix)]
    let bytes = std::os::unix::ffi::OsStrExt::as_bytes(path.as_os_str()).to_vec();
    #[cfg(not(unix))]
    let bytes = path.to_str()?.replace('\\', "/").into_bytes();
    // The empty authority: a path that begins with "//" stays a path.
    let mut uri = String::from("file://");
    for b in bytes {
        if b.is_ascii_alphanumeric() || b"/-._~".contains(&b) {
            uri.push(b as char);
        } else {
            uri.push_str(&format!("%{b:02X}"));
        }
    }
    uri.push_str("?mode=ro&immutable=1");
    Some(uri)
}

/// A converted bag's MCAP file, removed when dropped, and what was left
/// out of it (messages a damaged bag could not place), said once per cause.
#[derive(Debug)]
pub struct Converted(pub PathBuf, pub Vec<String>);

impl Drop for Converted {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// `path` (a `.db3` bag file) carried over into a new MCAP file in the
/// system's temporary directory; with [`Compression::Message`], each
/// payload decompressed on the way.
pub fn to_temp_mcap(path: &Path, compression: Compression) -> Result<Converted, String> {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("bag");
    let out = temp_path(stem, ".mcap");
    let file = std::fs::File::create(&out).map_err(|e| format!("cannot write {}: {e}", out.display()))?;
    // Removed on every return from here, an error's too.
    let mut converted = Converted(out, Vec::new());
    let unpack = compression == Compression::Message;
    converted.1 = write_mcap(path, std::io::BufWriter::new(file), u64::MAX, unpack)?.1;
    Ok(converted)
}

/// A `.db3` bag's messages as an MCAP file's bytes, in memory (a small
/// bag, a test); `limit` bounds the payload bytes carried over.
pub fn to_mcap(path: &Path, limit: u64) -> Result<Vec<u8>, String> {
    Ok(write_mcap(path, Cursor::new(Vec::new()), limit, false)?
        .0
        .into_inner())
}

fn write_mcap<W: Write + Seek>(
    path: &Path,
    out: W,
    limit: u64,
    unpack: bool,
) -> Result<(W, Vec<String>), String> {
    let sql = |e: rusqlite::Error| e.to_string();
    let db = open_read_only(path)?;
    // Jazzy and later store each type's definition; Humble stores none,
    // and the readers here know the ROS 2 types by name.
    let mut definitions: BTreeMap<String, (String, Vec<u8>)> = BTreeMap::new();
    let has_definitions = db
        .query_row(
            "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = 'message_definitions'",
            [],
            |r| r.get::<_, i64>(0),
        )
        .map_err(sql)?
        > 0;
    if has_definitions {
        let mut q = db
            .prepare("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")
            .map_err(sql)?;
        let rows = q
            .query_map([], |r| {
                // TEXT as rosbag2 and rosbags write it; a BLOB is taken too.
                let def = match r.get_ref(2)? {
                    rusqlite::types::ValueRef::Text(t) | rusqlite::types::ValueRef::Blob(t) => t.to_vec(),
                    _ => Vec::new(),
                };
                Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?, def))
            })
            .map_err(sql)?;
        for row in rows {
            let (ty, enc, def) = row.map_err(sql)?;
            definitions.insert(ty, (enc, def));
        }
    }
    // Uncompressed: the images are most of it, and compressing them would
    // cost more time than the disk it saves.
    let mut writer = mcap::WriteOptions::new()
        .library("matchpolicy sqlite_bag")
        .compression(None)
        .create(out)
        .map_err(|e| e.to_string())?;
    let mut channels: BTreeMap<i64, u16> = BTreeMap::new();
    let mut schemas: BTreeMap<String, u16> = BTreeMap::new();
    {
        let mut q = db
            .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
            .map_err(sql)?;
        let rows = q
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, String>(3)?,
                ))
            })
            .map_err(sql)?;
        for row in rows {
            let (id, name, ty, format) = row.map_err(sql)?;
            let schema = match schemas.get(&ty) {
                Some(&s) => s,
                None => {
                    let (enc, def) = definitions
                        .get(&ty)
                        .cloned()
                        .unwrap_or_else(|| ("ros2msg".into(), Vec::new()));
                    let s = writer.add_schema(&ty, &enc, &def).map_err(|e| e.to_string())?;
                    schemas.insert(ty.clone(), s);
                    s
                }
            };
            let c = writer
                .add_channel(schema, &name, &format, &BTreeMap::new())
                .map_err(|e| format!("topic {name}: {e}"))?;
            channels.insert(id, c);
        }
    }
    if channels.is_empty() {
        return Err("a rosbag2 sqlite3 bag without topics".into());
    }
    let mut q = db.prepare(in_time_order(&db)?).map_err(sql)?;
    let mut rows = q.query([]).map_err(sql)?;
    let (mut carried, mut sequence) = (0u64, 0u32);
    let (mut orphans, mut before_epoch) = (0usize, 0usize);
    while let Some(r) = rows.next().map_err(sql)? {
        let topic: i64 = r.get(0).map_err(sql)?;
        let stamp: i64 = r.get(1).map_err(sql)?;
        let data = r
            .get_ref(2)
            .map_err(sql)?
            .as_blob()
            .map_err(|e| format!("a message's data: {e}"))?;
        // A message the bag cannot place is left out, not the bag: the
        // rest of it is as good as any recording's.
        let Some(&channel_id) = channels.get(&topic) else {
            orphans += 1;
            continue;
        };
        let Ok(log_time) = u64::try_from(stamp) else {
            before_epoch += 1;
            continue;
        };
        let unpacked;
        let data = if unpack {
            use std::io::Read;
            let mut v = Vec::new();
            zstd::stream::read::Decoder::new(data)
                .and_then(|d| d.take(MAX_MESSAGE).read_to_end(&mut v))
                .map_err(|e| format!("a message-compressed bag's payload (topic id {topic}): {e}"))?;
            unpacked = v;
            &unpacked[..]
        } else {
            data
        };
        carried += data.len() as u64;
        if carried > limit {
            return Err(format!(
                "the bag's messages exceed {} MiB; convert it to MCAP (`ros2 bag convert`) to read it in parts",
                limit >> 20
            ));
        }
        sequence = sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time,
            publish_time: log_time,
        };
        writer
            .write_to_known_channel(&header, data)
            .map_err(|e| e.to_string())?;
    }
    writer.finish().map_err(|e| e.to_string())?;
    let mut out = writer.into_inner();
    out.flush().map_err(|e| e.to_string())?;
    let mut left_out = Vec::new();
    if orphans > 0 {
        left_out.push(format!(
            "{orphans} message(s) of a topic id the bag's topics table lacks, left out"
        ));
    }
    if before_epoch > 0 {
        left_out.push(format!("{before_epoch} message(s) stamped before 1970, left out"));
    }
    Ok((out, left_out))
}

/// A rosbag2 sqlite3 file written the way Humble's rosbag2 writes one (its
/// `topics` and `messages` tables, the timestamp index) from an MCAP
/// file's channels and messages: what the tests record their sqlite3 bags
/// with.
pub fn from_mcap(mcap_bytes: &[u8], out: &Path) -> Result<(), String> {
    let db = Connection::open(out).map_err(|e| e.to_string())?;
    db.execute_batch(
        "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
         INSERT INTO schema VALUES (3, 'humble');
         CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);
         CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
             serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
         CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL,
             data BLOB NOT NULL);
         CREATE INDEX timestamp_idx ON messages (timestamp ASC);
         BEGIN;",
    )
    .map_err(|e| e.to_string())?;
    let mut topics: BTreeMap<u16, i64> = BTreeMap::new();
    for m in mcap::MessageStream::new(mcap_bytes).map_err(|e| e.to_string())? {
        let m = m.map_err(|e| e.to_string())?;
        let id = match topics.get(&m.channel.id) {
            Some(&id) => id,
            None => {
                let ty = m
                    .channel
                    .schema
                    .as_ref()
                    .map_or(String::new(), |s| s.name.clone());
                db.execute(
                    "INSERT INTO topics(name, type, serialization_format, offered_qos_profiles) VALUES (?1, ?2, ?3, '')",
                    (&m.channel.topic, &ty, &m.channel.message_encoding),
                )
                .map_err(|e| e.to_string())?;
                let id = db.last_insert_rowid();
                topics.insert(m.channel.id, id);
                id
            }
        };
        let stamp = i64::try_from(m.log_time).map_err(|e| e.to_string())?;
        db.execute(
            "INSERT INTO messages(topic_id, timestamp, data) VALUES (?1, ?2, ?3)",
            (id, stamp, &m.data[..]),
        )
        .map_err(|e| e.to_string())?;
    }
    db.execute_batch("COMMIT;").map_err(|e| e.to_string())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh directory for test `name` and the path `file` in it,
    /// holding [`recording`] as a Humble-layout `.db3` bag.
    fn bag(name: &str, file: &str) -> (PathBuf, PathBuf) {
        let dir = std::env::temp_dir().join(format!("mp-db3-{name}{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let db3 = dir.join(file);
        from_mcap(&recording(), &db3).expect("db3");
        (dir, db3)
    }

    fn recording() -> Vec<u8> {
        let mut w = mcap::WriteOptions::new()
            .create(Cursor::new(Vec::new()))
            .expect("writer");
        let s = w
            .add_schema("std_msgs/msg/String", "ros2msg", b"string data")
            .expect("schema");
        let c = w
            .add_channel(s, "/task", "cdr", &BTreeMap::new())
            .expect("channel");
        let t = w
            .add_channel(s, "/note", "cdr", &BTreeMap::new())
            .expect("channel");
        for (i, (ch, stamp)) in [(c, 30u64), (t, 10), (c, 20)].into_iter().enumerate() {
            let header = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: i as u32,
                log_time: stamp,
                publish_time: stamp,
            };
            w.write_to_known_channel(&header, &[i as u8; 3]).expect("message");
        }
        w.finish().expect("finish");
        w.into_inner().into_inner()
    }

    #[test]
    fn a_db3_bag_reads_as_its_mcap_in_time_order() {
        let (dir, db3) = bag("", "bag_0.db3");
        assert_eq!(&std::fs::read(&db3).expect("read")[..16], MAGIC);
        let back = to_mcap(&db3, 1 << 20).expect("carried over");
        let got: Vec<(String, u64, Vec<u8>)> = mcap::MessageStream::new(&back)
            .expect("mcap")
            .map(|m| {
                let m = m.expect("message");
                (m.channel.topic.clone(), m.log_time, m.data.to_vec())
            })
            .collect();
        assert_eq!(
            got,
            vec![
                ("/note".to_owned(), 10, vec![1; 3]),
                ("/task".to_owned(), 20, vec![2; 3]),
                ("/task".to_owned(), 30, vec![0; 3]),
            ]
        );
        // The payload bound is a clear error, not an allocation.
        let err = to_mcap(&db3, 5).expect_err("over the limit");
        assert!(err.contains("ros2 bag convert"), "{err}");
        // The temporary MCAP holds the same and is gone once dropped.
        let temp = to_temp_mcap(&db3, Compression::None).expect("temporary");
        assert_eq!(std::fs::read(&temp.0).expect("temp"), back);
        let at = temp.0.clone();
        drop(temp);
        assert!(!at.exists());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn messages_a_damaged_bag_cannot_place_are_left_out_and_said() {
        let (dir, db3) = bag("lie-", "lie.db3");
        let db = Connection::open(&db3).expect("open");
        db.execute("UPDATE messages SET topic_id = 99 WHERE timestamp = 10", [])
            .expect("orphan");
        db.execute("UPDATE messages SET timestamp = -1 WHERE timestamp = 30", [])
            .expect("stamp");
        drop(db);
        let c = to_temp_mcap(&db3, Compression::None).expect("the rest is read");
        let bytes = std::fs::read(&c.0).expect("temp");
        let kept: Vec<u64> = mcap::MessageStream::new(&bytes)
            .expect("mcap")
            .map(|m| m.expect("message").log_time)
            .collect();
        assert_eq!(kept, vec![20]);
        assert_eq!(c.1.len(), 2, "{:?}", c.1);
        assert!(
            c.1[0].contains("topic id") && c.1[1].contains("before 1970"),
            "{:?}",
            c.1
        );
        drop(c);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn rosbag2s_compression_modes_are_read_from_its_metadata() {
        let meta = |mode: &str, format: &str| {
            format!(
                "rosbag2_bagfile_information:\n  compression_format: {format}\n  compression_mode: {mode}\n"
            )
        };
        assert_eq!(compression(&meta("\"\"", "\"\"")), Ok(Compression::None));
        assert_eq!(
            compression("rosbag2_bagfile_information:\n  version: 5\n"),
            Ok(Compression::None)
        );
        assert_eq!(compression(&meta("FILE", "zstd")), Ok(Compression::File));
        assert_eq!(compression(&meta("MESSAGE", "zstd")), Ok(Compression::Message));
        assert!(
            compression(&meta("MESSAGE", "lz4"))
                .expect_err("lz4")
                .contains("zstd")
        );
    }

    #[test]
    fn a_file_that_is_not_a_bag_says_so() {
        let dir = std::env::temp_dir().join(format!("mp-db3-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let f = dir.join("broken.db3");
        let mut bytes = MAGIC.to_vec();
        bytes.extend([7u8; 200]);
        std::fs::write(&f, bytes).expect("write");
        let err = to_mcap(&f, 1 << 20).expect_err("not a bag");
        // SQLite's own words (the bundled one, so they do not move).
        assert!(
            err.contains("not a database") || err.contains("malformed"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_wal_mode_bag_is_read_without_files_beside_it() {
        // A path SQLite's URIs must escape.
        let (dir, db3) = bag("wal-", "wal bag%#?.db3");
        let plain = to_mcap(&db3, 1 << 20).expect("rollback journal");
        let db = Connection::open(&db3).expect("open");
        let mode: String = db
            .query_row("PRAGMA journal_mode=WAL", [], |r| r.get(0))
            .expect("wal");
        assert_eq!(mode, "wal");
        drop(db);
        assert!(in_wal_mode(&db3) && !beside(&db3, "-wal").exists());
        // Read, it leaves no shared-memory file even while open (which a
        // directory the reader cannot write would refuse).
        let reader = open_read_only(&db3).expect("immutable");
        let n: i64 = reader
            .query_row("SELECT count(*) FROM messages", [], |r| r.get(0))
            .expect("count");
        assert_eq!(n, 3);
        assert!(!beside(&db3, "-shm").exists() && !beside(&db3, "-wal").exists());
        drop(reader);
        assert_eq!(to_mcap(&db3, 1 << 20).expect("wal mode"), plain);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_bag_being_recorded_in_wal_mode_is_read_with_its_journal() {
        let (dir, db3) = bag("rec-", "recording.db3");
        // The recorder, still open: WAL mode, nothing checkpointed, and a
        // fourth message only in the journal.
        let recorder = Connection::open(&db3).expect("open");
        let _: String = recorder
            .query_row("PRAGMA journal_mode=WAL", [], |r| r.get(0))
            .expect("wal");
        recorder
            .execute_batch("PRAGMA wal_autocheckpoint=0; INSERT INTO messages(topic_id, timestamp, data) SELECT topic_id, 40, data FROM messages WHERE timestamp = 30;")
            .expect("insert");
        assert!(beside(&db3, "-wal").exists());
        let back = to_mcap(&db3, 1 << 20).expect("read beside the recorder");
        let stamps: Vec<u64> = mcap::MessageStream::new(&back)
            .expect("mcap")
            .map(|m| m.expect("message").log_time)
            .collect();
        assert_eq!(stamps, vec![10, 20, 30, 40], "the journal's message is read");
        // Through a symlink elsewhere (a git-annex or DVC dataset), the
        // journal beside the target is found all the same.
        #[cfg(unix)]
        {
            let link = dir.join("linked").join("bag.db3");
            std::fs::create_dir_all(link.parent().expect("parent")).expect("dir");
            std::os::unix::fs::symlink(&db3, &link).expect("symlink");
            assert_eq!(to_mcap(&link, 1 << 20).expect("through the link"), back);
        }
        drop(recorder);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_bag_without_a_timestamp_index_is_read_in_time_order_without_a_sort() {
        let (dir, db3) = bag("noidx-", "noindex.db3");
        let indexed = to_mcap(&db3, 1 << 20).expect("indexed");
        let db = Connection::open(&db3).expect("open");
        // Out of time order in the table, and no index: another writer's.
        db.execute_batch(
            "DROP INDEX timestamp_idx;
             UPDATE messages SET id = id + 100 WHERE timestamp = 10;",
        )
        .expect("unindex");
        drop(db);
        assert_eq!(to_mcap(&db3, 1 << 20).expect("unindexed"), indexed);
        // Neither query sorts the messages (SQLite's plan says where it would).
        let plan = |db: &Connection| {
            let q = in_time_order(db).expect("query");
            let mut s = db.prepare(&format!("EXPLAIN QUERY PLAN {q}")).expect("plan");
            let rows = s.query_map([], |r| r.get::<_, String>(3)).expect("rows");
            rows.map(|r| r.expect("row")).collect::<Vec<_>>().join("; ")
        };
        let unindexed = Connection::open_with_flags(&db3, OpenFlags::SQLITE_OPEN_READ_ONLY).expect("ro");
        let p = plan(&unindexed);
        assert!(!p.contains("TEMP B-TREE"), "{p}");
        let db = Connection::open(&db3).expect("open");
        db.execute_batch("CREATE INDEX timestamp_idx ON messages (timestamp ASC);")
            .expect("index");
        let p = plan(&db);
        assert!(!p.contains("TEMP B-TREE") && p.contains("timestamp_idx"), "{p}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
