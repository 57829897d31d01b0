"""A long run's .rrd in parts: the names, each part one recording that opens alone, the
size limit over all parts, the recorder's rolling, and a run's parts in place."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from eprecon.geometry.volume import VoxelGrid
from pipeline.record import Recorder, RerunSink, paths
from pipeline.record.paths import part_path, recording_parts
from tests.pipeline import test_run

# The run tests' module-wide fixtures: a tiny ScanNet scene and network.
scene = test_run.scene
checkpoint = test_run.checkpoint


def _entities(path: Path) -> dict[str, list[object]]:
    """Entity path -> its chunks, from one .rrd file."""
    out: dict[str, list[object]] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        out.setdefault(str(chunk.entity_path).strip("/"), []).append(chunk)
    return out


def _frames(path: Path, entity: str) -> list[int]:
    """The frame-timeline values of `entity`'s rows in one .rrd file."""
    frames = []
    for chunk in _entities(path).get(entity, []):
        batch = chunk.to_record_batch()
        if paths.TIMELINE_FRAME in batch.schema.names:
            frames += batch.column(paths.TIMELINE_FRAME).to_pylist()
    return sorted(frames)


def test_part_paths_are_numbered_after_the_first(tmp_path):
    first = tmp_path / "recording.rrd"
    assert part_path(first, 0) == first
    assert part_path(first, 1) == tmp_path / "recording.part1.rrd"
    assert part_path(tmp_path / "recording.partial.rrd", 12).name == \
        "recording.partial.part12.rrd"
    with pytest.raises(ValueError, match="part number"):
        part_path(first, -1)
    assert recording_parts(first) == []
    for k in (0, 1, 2, 4):  # part 3 missing: part 4 is not this recording's
        part_path(first, k).write_bytes(b"")
    assert recording_parts(first) == [part_path(first, k) for k in range(3)]


def test_a_new_part_is_the_same_recording_and_opens_alone(tmp_path):
    sink = RerunSink(tmp_path / "r.rrd", recording_id="parted")
    sink.log_summary("run_config", {"model": "tiny"})
    sink.log_latency("pose", 1.0, frame=0)
    first = sink.next_part()
    sink.log_latency("pose", 2.0, frame=1)
    second = sink.next_part()
    sink.log_latency("pose", 3.0, frame=2)
    sink.close()
    assert (first, second) == (tmp_path / "r.part1.rrd", tmp_path / "r.part2.rrd")
    assert sink.parts == [tmp_path / "r.rrd", first, second]
    for k, part in enumerate(sink.parts):
        reader = rr.chunk.RrdReader(str(part))
        assert [(s.application_id, s.recording_id) for s in reader.recordings()] == \
            [(paths.APP_ID, "parted")]
        assert len(reader.blueprints()) == 1
        entities = _entities(part)
        # What every part holds, logged once at its start.
        for static in (paths.WORLD, paths.summary_entity("run_config")):
            assert all(c.is_static for c in entities[static])
        # Each row went to the part open when it was logged, and only there.
        assert _frames(part, paths.perf_entity("pose")) == [k]


def test_the_size_limit_counts_every_part(tmp_path):
    sink = RerunSink(tmp_path / "r.rrd", recording_id="limit", max_bytes=1_000_000)
    grid = VoxelGrid(origin_m=np.zeros(3), voxel_size_m=0.04, dims=(8, 8, 8))
    rng = np.random.default_rng(0)
    sink.log_voxels(0, "occupancy", rng.random((70_000, 3)), frame=0)  # ~0.9 MB
    sink.next_part()
    sink.log_fbv(1, grid, frame=1)  # light: logged while thinned
    sink.log_voxels(1, "occupancy", rng.random((10, 3)), frame=1)  # detail: left out
    sink.close()
    assert sink.parts[0].stat().st_size > 0.8e6 > sink.parts[1].stat().st_size
    assert sink.thinned_at_frame == 1
    assert _frames(sink.parts[1], paths.FBV) == [1]
    assert _frames(sink.parts[1], paths.voxel_entity("occupancy")) == []


def test_no_part_is_started_without_a_file_of_the_sinks_own(tmp_path):
    stream = rr.RecordingStream(paths.APP_ID, recording_id="callers")
    callers = RerunSink(tmp_path / "c.rrd", stream=stream)
    assert callers.next_part() is None
    callers.close()
    closed = RerunSink(tmp_path / "d.rrd")
    closed.close()
    assert closed.next_part() is None
    assert not part_path(tmp_path / "c.rrd", 1).exists()
    assert not part_path(tmp_path / "d.rrd", 1).exists()


def test_the_recorder_starts_a_part_every_n_fragments(tmp_path):
    recorder = Recorder.open(tmp_path, mcap=False, rrd_part_fragments=2)
    for fragment in range(5):
        recorder.rerun.log_latency("fusion", 1.0, fragment=fragment)
        recorder.on_fragment_done(fragment)
    recorder.close()
    assert recording_parts(tmp_path / "recording.rrd") == recorder.rerun.parts
    assert len(recorder.rerun.parts) == 3
    assert recorder.limit_notes("recording") == []
    with pytest.raises(ValueError, match="rrd_part_fragments"):
        Recorder(rrd_part_fragments=0)


def test_a_part_that_cannot_be_created_leaves_the_run_in_the_current_one(tmp_path):
    (tmp_path / "recording.part1.rrd").mkdir()  # where part 1 would go
    recorder = Recorder.open(tmp_path, mcap=False, rrd_part_fragments=1)
    for fragment in range(3):
        recorder.rerun.log_latency("fusion", 1.0, fragment=fragment)
        recorder.on_fragment_done(fragment)
    recorder.close()
    assert recorder.rerun.parts == [tmp_path / "recording.rrd"]
    rows = []
    for chunk in _entities(tmp_path / "recording.rrd")[paths.perf_entity("fusion")]:
        rows += chunk.to_record_batch().column(paths.TIMELINE_FRAGMENT).to_pylist()
    assert sorted(rows) == [0, 1, 2]
    [note] = recorder.limit_notes("recording")
    assert note.startswith("recording.rrd: part 1 could not be started (")
    assert note.endswith("part 0 holds the rest")


def test_a_run_leaves_its_parts_in_place_and_no_earlier_runs(scene, checkpoint, tmp_path,
                                                             capsys):
    from pipeline.cli import main
    from pipeline.profile import profile

    out = tmp_path / "out"
    out.mkdir()
    # An earlier run's recording in 8 parts, and a killed run's staged parts.
    for k in range(8):
        part_path(out / "recording.rrd", k).write_bytes(b"earlier run")
        part_path(out / "recording.partial.rrd", k).write_bytes(b"killed run")
    args = ["run", str(scene), "--out", str(out), "--checkpoint", str(checkpoint),
            "--no-mcap", "--threads", "1"]
    assert main([*args, "--rrd-part-fragments", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    fragments = summary["fragments"]
    assert 2 <= fragments < 8
    # A part per fragment, and one of what the run logs once the graph has finished
    # (the final mesh, the run's figures).
    names = ["recording.rrd"] + [f"recording.part{k}.rrd" for k in range(1, fragments + 1)]
    assert summary["rrd_parts"] == names
    # The writers' memory, beside the run's: a process that imported rerun.
    assert 30 < summary["rrd_writer_peak_rss_mb"] < summary["peak_rss_mb"]
    assert sorted(p.name for p in out.glob("recording*.rrd")) == sorted(names)
    ids = {s.recording_id for n in names for s in rr.chunk.RrdReader(str(out / n)).recordings()}
    assert len(ids) == 1
    line = [s for s in capsys.readouterr().out.splitlines()
            if s.startswith("open the recording:")]
    assert line == ["open the recording: rerun " + " ".join(str(out / n) for n in names)]
    # The profile reads every part.
    assert profile(out).fragments == fragments
    # The next run in one file leaves no part of this one.
    assert main([*args, "--rrd-part-fragments", "0"]) == 0
    assert sorted(p.name for p in out.glob("recording*.rrd")) == ["recording.rrd"]
    assert json.loads((out / "summary.json").read_text())["rrd_parts"] == ["recording.rrd"]
    code = main([*args, "--rrd-part-fragments", "-1"])
    assert code == 2
    assert "--rrd-part-fragments must be >= 0" in capsys.readouterr().err


def test_the_file_is_written_from_a_child_process_of_each_part(tmp_path):
    import os

    sink = RerunSink(tmp_path / "r.rrd", recording_id="child")
    first = sink._writer._proc
    sink.log_latency("pose", 1.0, frame=0)
    sink.flush()
    assert first.pid != os.getpid() and first.poll() is None
    sink.next_part()
    assert first.wait(timeout=30) == 0  # the part's writer is gone, with its memory
    sink.log_latency("pose", 2.0, frame=1)
    sink.close()
    assert sink._writer._proc.returncode == 0
    assert [_frames(p, paths.perf_entity("pose")) for p in sink.parts] == [[0], [1]]
    # In this process instead: the same rows.
    inline = RerunSink(tmp_path / "i.rrd", recording_id="child", in_process=True)
    inline.log_latency("pose", 1.0, frame=0)
    inline.close()
    assert _frames(tmp_path / "i.rrd", paths.perf_entity("pose")) == [0]


def test_a_writer_that_cannot_open_its_file_says_so_at_the_first_wait(tmp_path):
    from pipeline.record.rerun_writer import WriterError, WriterProcess

    # The constructor does not wait for the child (its start overlaps the run's).
    path = tmp_path / "missing" / "w.rrd"
    writer = WriterProcess(path, paths.APP_ID, "x")
    writer.log("a", "scalar", {"value": 1.0})
    with pytest.raises(WriterError, match=r"w\.rrd"):
        writer.flush()
    writer.close()  # the error was read; the child ends cleanly
    assert writer._proc.returncode == 0
    # A sink checks its first file itself, so that it fails as it is made.
    (tmp_path / "d.rrd").mkdir()
    with pytest.raises(OSError, match=r"d\.rrd"):
        RerunSink(tmp_path / "d.rrd")
    good = WriterProcess(tmp_path / "ok.rrd", paths.APP_ID, "x")
    good.flush()
    good.close()
    assert (tmp_path / "ok.rrd").stat().st_size > 0


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the killed writer's file
def test_a_writer_that_dies_stops_the_recording_and_keeps_what_it_wrote(tmp_path):
    import signal

    recorder = Recorder.open(tmp_path, mcap=False)
    sink = recorder.rerun
    sink.log_latency("pose", 1.0, frame=0)
    recorder.on_fragment_done(0)
    sink._writer._proc.send_signal(signal.SIGKILL)
    sink._writer._proc.wait(timeout=30)
    for frame in range(1, 4):  # nothing raises: the run goes on
        sink.log_latency("pose", 1.0, frame=frame)
        recorder.on_fragment_done(frame)
    recorder.close()
    assert sink.stopped.startswith("the .rrd writer failed: ")
    assert "process has gone" in sink.stopped
    assert sink.stopped_at_frame in (1, 2, 3)
    assert _frames(tmp_path / "recording.rrd", paths.perf_entity("pose")) == [0]
    [note] = recorder.limit_notes("recording")
    assert note.startswith("recording.rrd stopped at frame ")


def test_the_writer_finishes_the_file_when_the_run_is_killed(tmp_path):
    import subprocess
    import sys
    import time

    script = (
        "import os\n"
        "from pipeline.record import RerunSink\n"
        f"sink = RerunSink({str(tmp_path / 'k.rrd')!r}, recording_id='killed')\n"
        "sink.log_latency('pose', 1.0, frame=0)\n"
        "sink.flush()\n"
        "sink.log_latency('pose', 2.0, frame=1)\n"  # sent, not flushed
        "os.kill(os.getpid(), 9)\n")
    proc = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).parents[2],
                          capture_output=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    # The orphaned writer reads the end of its pipe, closes the file and exits.
    for _ in range(100):
        reader = rr.chunk.RrdReader(str(tmp_path / "k.rrd"))
        if _frames(tmp_path / "k.rrd", paths.perf_entity("pose")) == [0, 1]:
            break
        time.sleep(0.1)
    assert _frames(tmp_path / "k.rrd", paths.perf_entity("pose")) == [0, 1]
    assert [s.recording_id for s in reader.recordings()] == ["killed"]
