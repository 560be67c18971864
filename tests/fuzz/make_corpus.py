"""Makes the damaged-input corpus from one good recording, deterministically
(seed 0): byte-level damage anywhere in the file, and messages that lie
(re-encoded with the official mcap-ros2-support writer).

  cut-*        the file cut at 1-99 % (a copy in progress, a crash)
  flip-*       one byte flipped at a random offset
  zero-*       a 256-byte run zeroed
  nan-quat     NaN quaternions on /tf
  zero-quat    all-zero quaternions on /tf
  nan-trans    NaN translations on /tf
  huge-image   depth images claiming 100000 x 100000 with their real data
  short-depth  depth data shorter than height x step
  wrong-enc    16-bit depth declared 32FC1
  two-names    one instance id given two names on /labels
  db3-*        the same recording as a rosbag2 sqlite3 bag (Humble's
               layout, Python's sqlite3), then cut, flipped, or lying: a
               message of a topic id the topics table lacks, a negative
               timestamp

usage: make_corpus.py GOOD.mcap OUT_DIR
"""

import math
import random
import sqlite3
import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer


def rewrite(src, dst, change):
    """Every message decoded and written again, `change(topic, schema, msg)`
    applied first (it edits the message in place)."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        w = Writer(out)
        schemas = {}
        for schema, channel, message, m in reader.iter_decoded_messages():
            if schema.name not in schemas:
                schemas[schema.name] = w.register_msgdef(schema.name, schema.data.decode())
            change(channel.topic, schema.name, m)
            w.write_message(channel.topic, schemas[schema.name], m,
                            log_time=message.log_time, publish_time=message.publish_time)
        w.finish()


def on_tf(edit):
    def change(topic, schema, m):
        if topic == "/tf":
            for t in m.transforms:
                edit(t.transform)
    return change


def on_depth(edit):
    def change(topic, schema, m):
        if schema == "sensor_msgs/msg/Image" and "depth" in topic:
            edit(m)
    return change


def to_db3(src, dst, edit=None):
    """`src` as a Humble-layout rosbag2 sqlite3 file; `edit(db)` runs on
    it before it is closed."""
    db = sqlite3.connect(dst)
    db.executescript(
        "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);"
        "INSERT INTO schema VALUES (3, 'humble');"
        "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,"
        " serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);"
        "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,"
        " timestamp INTEGER NOT NULL, data BLOB NOT NULL);"
    )
    ids = {}
    with open(src, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic not in ids:
                cur = db.execute(
                    "INSERT INTO topics(name, type, serialization_format, offered_qos_profiles) VALUES (?, ?, ?, '')",
                    (channel.topic, schema.name, channel.message_encoding),
                )
                ids[channel.topic] = cur.lastrowid
            db.execute(
                "INSERT INTO messages(topic_id, timestamp, data) VALUES (?, ?, ?)",
                (ids[channel.topic], message.log_time, message.data),
            )
    if edit:
        edit(db)
    db.commit()
    db.close()


def cut_and_flip(data, out, name, cuts, flips, rng):
    """`data` cut at each of `cuts` percent, and `flips` copies with one
    byte flipped at a random offset, written as OUT/NAME-cut-PP, NAME-flip-KK."""
    stem, ext = name
    for pct in cuts:
        (out / f"{stem}cut-{pct:02d}{ext}").write_bytes(data[: len(data) * pct // 100])
    for k in range(flips):
        b = bytearray(data)
        at = rng.randrange(len(b))
        b[at] ^= 1 << rng.randrange(8)
        (out / f"{stem}flip-{k:02d}{ext}").write_bytes(bytes(b))


def main(good, out):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(good).read_bytes()
    rng = random.Random(0)
    cut_and_flip(data, out, ("", ".mcap"), (1, 10, 35, 60, 90, 99), 12, rng)
    for k in range(4):
        b = bytearray(data)
        at = rng.randrange(len(b) - 256)
        b[at:at + 256] = bytes(256)
        (out / f"zero-{k}.mcap").write_bytes(bytes(b))

    def quat(value):
        def edit(tr):
            tr.rotation.x = tr.rotation.y = tr.rotation.z = tr.rotation.w = value
        return edit

    def nan_trans(tr):
        tr.translation.x = math.nan

    def huge(m):
        m.width = m.height = 100000

    def short(m):
        m.data = bytes(m.data)[: len(m.data) // 3]

    def wrong_enc(m):
        if m.encoding == "16UC1":
            m.encoding = "32FC1"

    def two_names(topic, schema, m):
        if schema == "vision_msgs/msg/LabelInfo" and len(m.class_map) > 1:
            m.class_map[1].class_id = m.class_map[0].class_id

    cases = {
        "nan-quat": on_tf(quat(math.nan)),
        "zero-quat": on_tf(quat(0.0)),
        "nan-trans": on_tf(nan_trans),
        "huge-image": on_depth(huge),
        "short-depth": on_depth(short),
        "wrong-enc": on_depth(wrong_enc),
        "two-names": two_names,
    }
    for name, change in cases.items():
        rewrite(good, out / f"{name}.mcap", change)
    bag = out / "db3-good.db3.tmp"
    to_db3(good, bag)
    db3 = bag.read_bytes()
    bag.unlink()
    cut_and_flip(db3, out, ("db3-", ".db3"), (10, 50, 90), 6, rng)
    to_db3(good, out / "db3-orphan.db3", lambda db: db.execute("UPDATE messages SET topic_id = 999 WHERE id = 7"))
    to_db3(good, out / "db3-negative.db3", lambda db: db.execute("UPDATE messages SET timestamp = -5 WHERE id = 3"))
    n = len(list(out.glob("*.mcap"))) + len(list(out.glob("*.db3")))
    print(f"{out}: {n} damaged recordings from {good}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
