"""The disk-space check before a run: the estimate, and a run refused in one line before
anything is written when the disk cannot hold its recording."""

from __future__ import annotations

from collections import namedtuple
from pathlib import Path

import pytest

from pipeline import diskspace
from pipeline.cli import main
from pipeline.diskspace import (
    DiskSpaceError,
    check_free_space,
    recording_estimate_bytes,
    recording_limits,
)
from tests.data.fixtures import make_scannet

REPO = Path(__file__).resolve().parents[2]
Usage = namedtuple("Usage", "total used free")


def _free(monkeypatch, free_bytes: float) -> None:
    monkeypatch.setattr(diskspace.shutil, "disk_usage",
                        lambda path: Usage(10 * free_bytes, 9 * free_bytes, int(free_bytes)))


def test_the_estimate_follows_frames_and_what_is_recorded():
    assert recording_estimate_bytes(100, rrd=True, mcap=True) == pytest.approx(2.35e8)
    assert recording_estimate_bytes(100, rrd=False, mcap=True) == pytest.approx(2.2e8)
    assert recording_estimate_bytes(100, rrd=False, mcap=False) == 0.0
    # A limit caps the estimate.
    assert recording_estimate_bytes(100, rrd=True, mcap=True, max_bytes=1e8) == 1e8
    assert recording_estimate_bytes(100, rrd=True, mcap=True, max_bytes=1e9) == \
        pytest.approx(2.35e8)


def test_the_limit_is_shared_as_the_files_grow():
    mcap, rrd = recording_limits(2.35e9, rrd=True, mcap=True)
    assert mcap + rrd == 2_350_000_000
    assert rrd == pytest.approx(0.15e9, rel=1e-6) and mcap == pytest.approx(2.2e9, rel=1e-6)
    # One file written: it gets all of it.
    assert recording_limits(1e9, rrd=True, mcap=False) == (None, 1_000_000_000)
    assert recording_limits(1e9, rrd=False, mcap=True) == (1_000_000_000, None)
    assert recording_limits(None, rrd=True, mcap=True) == (None, None)
    with pytest.raises(ValueError, match="max_bytes"):
        recording_limits(0, rrd=True, mcap=True)


def test_check_passes_with_room_and_names_the_way_out_without(tmp_path, monkeypatch):
    _free(monkeypatch, 1e12)
    assert check_free_space(tmp_path / "new" / "out", 1000, True, True) > 0
    _free(monkeypatch, 1e9)
    with pytest.raises(DiskSpaceError) as err:
        check_free_space(tmp_path / "out", 1000, True, True)
    msg = str(err.value)
    assert "1000 frames" in msg and "2.4 GB" in msg and "1.0 GB free" in msg
    assert "--max-recording-gb G or --record review or --no-mcap or --no-rrd" in msg
    assert "\n" not in msg
    # Unknown length, or nothing recorded: nothing to check.
    assert check_free_space(tmp_path / "out", None, True, True) == 0.0
    assert check_free_space(tmp_path / "out", 1000, False, False) == 0.0


def test_a_run_that_would_fill_the_disk_is_refused_before_writing(tmp_path, monkeypatch,
                                                                 capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mesh.ply").write_bytes(b"an earlier run's mesh")
    _free(monkeypatch, 1e6)
    scene = make_scannet(tmp_path / "data")
    code = main(["run", str(scene), "--out", str(out), "--threads", "1",
                 "--checkpoint", str(REPO / "recordings" / "golden" / "tiny.safetensors")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "GB free" in err[0], err
    assert sorted(p.name for p in out.iterdir()) == ["mesh.ply"]
    assert (out / "mesh.ply").read_bytes() == b"an earlier run's mesh"
