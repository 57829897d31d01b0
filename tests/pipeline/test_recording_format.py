"""Recordings say their format: a recording of a later format is refused in one line by
replay, diff and run; one that predates the record (format 1) is read as it was."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.record.mcap_read import read_metadata
from pipeline.record.mcap_sink import FORMAT_RECORD, RECORDING_FORMAT, recording_format
from tests.pipeline.golden_cpu import ATOL_ARGS
from tests.pipeline.mcap_edit import rewrite_recording

REPO = Path(__file__).resolve().parents[2]
GOLDEN = REPO / "recordings" / "golden"


def with_format(src: Path, dst: Path, fmt: str | None) -> Path:
    """A copy of a recording whose format record says `fmt` (None: no record)."""

    def metadata(records: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
        out = {k: v for k, v in records.items() if k != FORMAT_RECORD}
        return out if fmt is None else {**out, FORMAT_RECORD: {"format": fmt}}

    return rewrite_recording(src, dst, metadata=metadata)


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
                 "--threads", "1", "--report", str(tmp_path / "replay.json"), *ATOL_ARGS])
    assert code == 0, capsys.readouterr().out
