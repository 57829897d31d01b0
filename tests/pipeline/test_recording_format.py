"""Recordings say their format: a recording of a later format is refused in one line by
replay, diff and run; one that predates the record (format 1) is read as it was."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.record.mcap_sink import (
    FORMAT_RECORD,
    RECORDING_FORMAT,
    read_metadata,
    recording_format,
)

REPO = Path(__file__).resolve().parents[2]
GOLDEN = REPO / "recordings" / "golden"


def with_format(src: Path, dst: Path, fmt: str | None) -> Path:
    """A copy of a recording whose format record says `fmt` (None: no record)."""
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
        for _, channel, message in reader.iter_messages(log_time_order=False):
            writer.add_message(channels[channel.id], message.log_time, message.data,
                               message.publish_time, message.sequence)
        for meta in reader.iter_metadata():
            if meta.name != FORMAT_RECORD:
                writer.add_metadata(meta.name, dict(meta.metadata))
        if fmt is not None:
            writer.add_metadata(FORMAT_RECORD, {"format": fmt})
        writer.finish()
    return dst


def test_recordings_say_their_format():
    assert recording_format(read_metadata(GOLDEN / "recording.mcap")) == RECORDING_FORMAT
    assert recording_format({}) == 1
    for bad in ("x", "0"):
        with pytest.raises(ValueError):
            recording_format({FORMAT_RECORD: {"format": bad}})


@pytest.mark.parametrize("command", ["replay", "diff", "run"])
def test_a_later_format_is_refused_in_one_line(tmp_path, capsys, command):
    newer = with_format(GOLDEN / "recording.mcap", tmp_path / "newer.mcap",
                        str(RECORDING_FORMAT + 1))
    args = {"replay": ["replay", str(newer), "--checkpoint", str(GOLDEN / "tiny.safetensors")],
            "diff": ["diff", str(GOLDEN / "recording.mcap"), str(newer)],
            "run": ["run", str(newer), "--out", str(tmp_path / "out"),
                    "--checkpoint", str(GOLDEN / "tiny.safetensors")]}[command]
    code = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and "newer.mcap" in err[0] and \
        f"recording format {RECORDING_FORMAT + 1} is newer" in err[0], err
    assert not (tmp_path / "out").exists()


def test_a_recording_without_the_record_replays_as_format_1(tmp_path, capsys):
    older = with_format(GOLDEN / "recording.mcap", tmp_path / "older.mcap", None)
    assert FORMAT_RECORD not in read_metadata(older)
    code = main(["replay", str(older), "--checkpoint", str(GOLDEN / "tiny.safetensors"),
                 "--threads", "1", "--report", str(tmp_path / "replay.json")])
    assert code == 0, capsys.readouterr().out
