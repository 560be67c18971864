"""Writes a recording as a rosbag2 sqlite3 bag with rosbags' own writer.

The `.db3` layout (tables, metadata.yaml, message definitions) is
rosbags', the reference Python implementation of rosbag2's storage, not
ours: every message's CDR bytes are carried over as recorded, under the
MCAP schema's message definition. mp-ingest must read the bag as it reads
the original.

With `file` or `message`, the bag is zstd-compressed as `ros2 bag record
--compression-mode file|message` compresses it (rosbags' compression).

usage: to_sqlite_with_rosbags.py IN.mcap OUT_BAG_DIR [file|message]
"""

import sys
from pathlib import Path

from mcap.reader import make_reader
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer


def main(src: str, dst: str, mode: str = "") -> None:
    out = Path(dst)
    conns = {}
    n = 0
    w = Writer(out, version=8, storage_plugin=StoragePlugin.SQLITE3)
    if mode:
        w.set_compression(CompressionMode[mode.upper()], CompressionFormat.ZSTD)
    with open(src, "rb") as f, w:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.topic not in conns:
                conns[channel.topic] = w.add_connection(
                    channel.topic,
                    schema.name,
                    msgdef=schema.data.decode(),
                    # The type hash is metadata this reader does not use
                    # (Humble's bags have none); rosbags' format wants one.
                    rihs01="RIHS01_" + "0" * 64,
                    serialization_format=channel.message_encoding,
                )
            w.write(conns[channel.topic], message.log_time, message.data)
            n += 1
    files = sorted(p.name for p in out.glob("*.db3*"))
    assert files, f"rosbags wrote no .db3 file into {out}"
    how = f", {mode}-compressed" if mode else ""
    print(f"{dst}: {n} messages on {len(conns)} topics written by rosbags as sqlite3{how} ({', '.join(files)})")


if __name__ == "__main__":
    main(*sys.argv[1:4])
