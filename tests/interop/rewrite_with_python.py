"""Rewrites a recording with the official Python writer (mcap-ros2-support).

Every message is decoded with mcap_ros2's decoder and encoded again by
mcap_ros2.writer.Writer under the same ROS 2 schemas, into a file whose
layout (chunk size, compression, record order, library string) is that
writer's, not ours. mp-ingest must read the result exactly as it reads
the original.

usage: rewrite_with_python.py IN.mcap OUT.mcap
"""

import sys

from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer


def main(src: str, dst: str) -> None:
    schemas = {}
    n = 0
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        writer = Writer(out, chunk_size=256 * 1024, compression=CompressionType.LZ4)
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            if schema.name not in schemas:
                schemas[schema.name] = writer.register_msgdef(schema.name, schema.data.decode())
            writer.write_message(
                channel.topic,
                schemas[schema.name],
                decoded,
                log_time=message.log_time,
                publish_time=message.publish_time,
            )
            n += 1
        writer.finish()
    print(f"{dst}: {n} messages rewritten by mcap-ros2-support ({len(schemas)} schemas, lz4 chunks)")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
