"""Reading our MCAP recordings: exact tensors (checksums verified), topics, metadata,
whether a file is complete. A cut file (a killed run, a full disk) reads up to its last
whole chunk. The writer is `pipeline.record.mcap_sink`."""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import (
    CRCValidationError,
    StreamReader,
    breakup_chunk,
)
from mcap_protobuf.decoder import DecoderFactory

from eprecon.data.frames import DataError
from pipeline.record import paths


@dataclass(frozen=True, eq=False)
class TensorRecord:
    """One recorded `eprecon.TensorSet`.

    Attributes:
        topic: where it was recorded (a stage's tensor topic).
        index: frame or fragment index; kind: "frame" or "fragment".
        timestamp_s: capture time, seconds.
        tensors: name -> array, exactly as recorded (checksums verified).
    """

    topic: str
    index: int
    kind: str
    timestamp_s: float
    tensors: dict[str, np.ndarray]


def _decode_tensor_set(path: Path, topic: str, msg: Any) -> TensorRecord:
    out: dict[str, np.ndarray] = {}
    for t in msg.tensors:
        data = bytes(t.data)
        where = f"{topic} {msg.kind} {msg.index}, tensor {t.name!r}"
        if hashlib.sha256(data).hexdigest() != t.sha256:
            raise DataError(path, f"{where} fails its sha256 check (corrupt recording)")
        try:
            dtype = np.dtype(t.dtype)
            shape = tuple(int(s) for s in t.shape)
            arr = np.frombuffer(data, dtype=dtype).reshape(shape).copy()
        except (TypeError, ValueError) as err:
            raise DataError(path, f"{where}: cannot rebuild a {t.dtype} {list(t.shape)} "
                                  f"array: {err}") from None
        out[t.name] = arr
    return TensorRecord(topic=topic, index=int(msg.index), kind=str(msg.kind),
                        timestamp_s=float(msg.timestamp_s), tensors=out)


def _iter_raw(path: Path, topics: set[str] | None
              ) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Messages in file order, by a linear scan with every chunk's CRC checked, that
    stops at the first incomplete record (a killed run's file).

    Never through the file's index: measured on the golden with 64 bytes of a chunk
    header zeroed, the indexed reader (even with `validate_crcs`) read every message
    without an error and the replay then saw wrong tensors. Every caller reads most of
    the file anyway."""
    with open(path, "rb") as f:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        records = StreamReader(f, emit_chunks=True, validate_crcs=True).records
        while True:
            try:
                record = next(records)
                if isinstance(record, Chunk):
                    # A zero CRC means "none" to MCAP, so a damaged chunk header (CRC and
                    # compression zeroed) would pass unchecked and its compressed bytes
                    # be parsed as records: ours always carry a CRC.
                    if record.uncompressed_crc == 0:
                        raise DataError(path, f"corrupt recording: a chunk without a "
                                              f"checksum before byte {f.tell()}")
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except CRCValidationError:
                        raise
                    except Exception as err:  # the decompressor's or the record parser's
                        # A whole chunk was read (a cut file ends before that), so any
                        # failure inside it is damage.
                        raise DataError(path, f"corrupt recording: a chunk before byte "
                                              f"{f.tell()} does not decode "
                                              f"({type(err).__name__})") from None
                else:
                    inner = [record]
            except StopIteration:
                return
            except InvalidMagic:
                raise DataError(path, "not an MCAP file") from None
            except CRCValidationError as err:
                raise DataError(path, f"corrupt recording: {err}") from None
            except (EndOfFile, struct.error, ValueError):
                # The cut of a killed run: a record (usually the chunk being written)
                # ends early. Everything before it is complete. A file that still ends
                # with its footer was not cut: its middle is damaged.
                if recording_is_complete(path):
                    raise DataError(path, f"corrupt recording: unreadable records after "
                                          f"byte {f.tell()}") from None
                return
            for rec in inner:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    channel = channels.get(rec.channel_id)
                    if channel is None or (topics is not None and channel.topic not in topics):
                        continue
                    yield schemas.get(channel.schema_id), channel, rec


def iter_tensors(path: str | Path, topic: str | Iterable[str] | None = None
                 ) -> Iterator[TensorRecord]:
    """The exact-tensor messages of a recording, in file order, checksums verified.

    Args:
        path: an MCAP file written by `McapSink` (complete, or cut short by a kill).
        topic: one topic or several to read; None reads every tensor topic.
    Raises:
        DataError: a missing or non-MCAP file, or a tensor whose checksum fails.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "recording is missing")
    topics = {topic} if isinstance(topic, str) else (None if topic is None else set(topic))
    decoders = DecoderFactory()
    cache: dict[int, Any] = {}
    for schema, channel, message in _iter_raw(path, topics):
        if schema is None or schema.name != paths.TENSOR_SET_MESSAGE:
            continue
        if topics is None and channel.topic.endswith("/hashes"):
            continue  # a review recording's hashes hold no tensors (`iter_hashes`)
        decode = cache.get(schema.id)
        if decode is None:
            decode = decoders.decoder_for(channel.message_encoding, schema)
            cache[schema.id] = decode
        yield _decode_tensor_set(path, channel.topic, decode(message.data))


def iter_hashes(path: str | Path, topic: str | Iterable[str]
                ) -> Iterator[tuple[str, int, dict[str, str]]]:
    """A review recording's tensor hashes (`paths.hash_topic`), in file order:
    (kind, index, tensor name -> SHA-256 of its C-order little-endian bytes)."""
    path = Path(path)
    topics = {topic} if isinstance(topic, str) else set(topic)
    decoders = DecoderFactory()
    for schema, channel, message in _iter_raw(path, topics):
        if schema is None or schema.name != paths.TENSOR_SET_MESSAGE:
            continue
        msg = decoders.decoder_for(channel.message_encoding, schema)(message.data)
        yield str(msg.kind), int(msg.index), {t.name: t.sha256 for t in msg.tensors}


def read_tensors(path: str | Path, topic: str | Iterable[str] | None = None
                 ) -> list[TensorRecord]:
    """All of `iter_tensors` as a list."""
    return list(iter_tensors(path, topic))


def recorded_topics(path: str | Path) -> dict[str, str]:
    """topic -> schema name of every channel with at least one readable message."""
    out: dict[str, str] = {}
    for schema, channel, _ in _iter_raw(Path(path), None):
        out.setdefault(channel.topic, schema.name if schema is not None else "")
    return out


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """name -> key/value of every metadata record (e.g. summaries), also of a cut file.

    Metadata records sit between chunks, so the scan skips chunk contents unread.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "recording is missing")
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except InvalidMagic:
                raise DataError(path, "not an MCAP file") from None
            except (EndOfFile, struct.error):
                break
            if isinstance(record, Metadata):
                out[record.name] = dict(record.metadata)
    return out


def recording_is_complete(path: str | Path) -> bool:
    """Whether the file ends with its summary and footer (False for a killed run's file)."""
    with open(path, "rb") as f:
        try:
            return make_reader(f).get_summary() is not None
        except (McapError, struct.error, ValueError, EOFError, OSError):
            return False
