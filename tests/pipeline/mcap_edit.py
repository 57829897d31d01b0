"""A test helper: a copy of an MCAP recording with its messages or metadata edited."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


def rewrite_recording(src: Path, dst: Path,
                      message: Callable[[str, bytes], bytes] | None = None,
                      metadata: Callable[[dict[str, dict[str, str]]],
                                         dict[str, dict[str, str]]] | None = None) -> Path:
    """Copy `src` to `dst` record by record: every message's bytes through
    `message(topic, data)`, and the metadata records (name -> key/value) through
    `metadata(records)`; schemas and channels as they were."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        summary = reader.get_summary()
        writer = Writer(f_out, compression=CompressionType.ZSTD)
        writer.start(profile="", library="eprecon-test")
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data)
                   for sid, s in summary.schemas.items()}
        channels = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                 schemas[c.schema_id], c.metadata)
                    for cid, c in summary.channels.items()}
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            data = msg.data if message is None else message(channel.topic, msg.data)
            writer.add_message(channels[channel.id], msg.log_time, data, msg.publish_time,
                               msg.sequence)
        records = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for name, values in (records if metadata is None else metadata(records)).items():
            writer.add_metadata(name, values)
        writer.finish()
    return dst
