"""A disk that fills up mid-run: the MCAP recording stops where the disk did (readable,
replayable up to there), the run goes on, and its outputs and summary say so. A size
limit (`--max-recording-gb`) thins, then stops, the MCAP and the .rrd alike."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.record import iter_tensors, paths
from pipeline.record import mcap_sink as mcap_module
from pipeline.record.mcap_sink import McapSink
from pipeline.replay.recording import Recording
from tests.pipeline.test_model_stages import make_scene, tiny_network


class _FullAfter:
    """A binary file that takes `limit` bytes, then fails as a full disk does."""

    def __init__(self, path: Path, limit: int) -> None:
        self._f = open(path, "wb")
        self.limit, self.written = limit, 0

    def write(self, data: bytes) -> int:
        if self.written + len(data) > self.limit:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.written += len(data)
        return self._f.write(data)

    def __getattr__(self, name: str):
        return getattr(self._f, name)


def _full_disk(monkeypatch, limit: int) -> None:
    real_open = open

    def fake_open(path, mode="r", *args, **kw):
        if str(path).endswith(".mcap") and "w" in mode:
            return _FullAfter(Path(path), limit)
        return real_open(path, mode, *args, **kw)

    monkeypatch.setattr(mcap_module, "open", fake_open, raising=False)


def test_the_sink_stops_at_a_full_disk_and_keeps_what_it_wrote(tmp_path, monkeypatch):
    _full_disk(monkeypatch, 40_000)
    sink = McapSink(tmp_path / "r.mcap", chunk_size=4096)
    rng = np.random.default_rng(0)
    for i in range(40):
        sink.log_tensors("t/x", i, {"a": rng.random(2000).astype(np.float32)},
                         timestamp_s=i / 10, kind="frame")
        sink.flush()
    assert sink.stopped == "no space left on device" and sink.stopped_at_s is not None
    sink.log_summary("after", {"k": 1})  # a no-op now, not an error
    sink.close()
    got = [r.index for r in iter_tensors(tmp_path / "r.mcap", "t/x")]
    assert 0 < len(got) < 40 and got == list(range(len(got)))
    # Any other write error is still an error.
    monkeypatch.undo()
    other = McapSink(tmp_path / "o.mcap")
    other._file.write = lambda data: (_ for _ in ()).throw(OSError(errno.EIO, "I/O error"))
    with pytest.raises(OSError, match="I/O error"):
        other.close()


def test_a_run_whose_disk_fills_up_goes_on_and_says_so(tmp_path, monkeypatch, capsys):
    from eprecon.model.checkpoint import save_checkpoint

    scene = make_scene(tmp_path / "scene")
    net = tiny_network()
    ckpt = save_checkpoint(tmp_path / "tiny.safetensors", net, net.config)
    # The whole recording takes ~4.5 MB: the disk fills up part way.
    _full_disk(monkeypatch, 3_500_000)
    out = tmp_path / "out"
    code = main(["run", str(scene), "--out", str(out), "--checkpoint", str(ckpt),
                 "--no-rrd", "--threads", "1", "--record", "full"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "recording.mcap stopped" in err and "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["fragments"] == 2 and (out / "mesh.ply").stat().st_size > 0
    assert any("recording.mcap stopped" in n for n in summary["notes"])
    # The stages run in threads, so how far each stage's topic got before the disk
    # filled depends on their order: what holds in every order is that each topic is
    # an unbroken prefix, something was kept, and the run's last output was not.
    rec = Recording(out / "recording.mcap")
    assert not rec.complete
    kept = {s: sorted(rec.stage(s)) for s in rec.stages}
    assert kept["capture"] and all(v == list(range(len(v))) for v in kept.values())
    assert len(kept.get("fusion", [])) < summary["fragments"]


def test_a_size_limit_thins_then_stops_the_recording(tmp_path):
    from eprecon.geometry.camera import Intrinsics
    from pipeline.messages import FrameMsg

    sink = McapSink(tmp_path / "r.mcap", chunk_size=8192, max_bytes=200_000)
    rng = np.random.default_rng(0)
    k = Intrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)
    for i in range(60):
        # Each frame: its exact tensors (replay's) and its camera image (a person's).
        sink.log_tensors(paths.tensor_topic("capture"), i,
                         {"a": rng.random(3000).astype(np.float32)}, timestamp_s=i / 10,
                         kind="frame")
        noise = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)
        sink.log_frame(FrameMsg(i, i / 10, noise, k, np.eye(4)))
        sink.flush()
    assert sink.thinned_at_s is not None and sink.stopped == "the 0.0002 GB limit"
    assert sink.stopped_at_s > sink.thinned_at_s
    sink.close()
    assert (tmp_path / "r.mcap").stat().st_size <= 200_000 + 2 * 8192 + 4096
    got = [r.index for r in iter_tensors(tmp_path / "r.mcap", paths.tensor_topic("capture"))]
    assert 0 < len(got) < 60 and got == list(range(len(got)))
    # The images go on after the tensors stop.
    from pipeline.record.mcap_read import _iter_raw

    images = sum(1 for _ in _iter_raw(tmp_path / "r.mcap", {paths.TOPIC_IMAGE}))
    assert len(got) < images < 60
    with pytest.raises(ValueError, match="max_bytes"):
        McapSink(tmp_path / "bad.mcap", max_bytes=0)


def test_run_with_a_recording_limit_says_where_it_thinned(tmp_path, capsys):
    from eprecon.model.checkpoint import save_checkpoint

    scene = make_scene(tmp_path / "scene")
    net = tiny_network()
    ckpt = save_checkpoint(tmp_path / "tiny.safetensors", net, net.config)
    out = tmp_path / "out"
    # ~4.5 MB unlimited: 3 MB thins it part way.
    code = main(["run", str(scene), "--out", str(out), "--checkpoint", str(ckpt),
                 "--no-rrd", "--threads", "1", "--max-recording-gb", "0.003",
                 "--record", "full"])
    err = capsys.readouterr().err
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["max_recording_gb"] == 0.003 and summary["fragments"] == 2
    assert any("recording.mcap thinned from" in n for n in summary["notes"])
    assert "thinned" in err
    assert (out / "recording.mcap").stat().st_size <= 3_000_000 + (4 << 20)
    # With the .rrd as well: it gets its share of the limit.
    code = main(["run", str(scene), "--out", str(tmp_path / "both"), "--checkpoint",
                 str(ckpt), "--threads", "1", "--max-recording-gb", "0.003",
                 "--record", "full"])
    assert code == 0, capsys.readouterr().err
    notes = json.loads((tmp_path / "both" / "summary.json").read_text())["notes"]
    # The .rrd's size is its file's, which Rerun's writer grows in batches: at this tiny
    # share (0.2 MB) one batch can carry it past 80 % and 100 % at once, so it may stop
    # without having thinned (`test_a_size_limit_thins_then_stops_the_rrd` thins it).
    assert any(n.startswith(("recording.rrd thinned from frame", "recording.rrd stopped"))
               for n in notes), notes
    assert (tmp_path / "both" / "recording.rrd").stat().st_size <= 3_000_000 * 0.07 + 1e6
    code = main(["run", str(scene), "--out", str(tmp_path / "x"), "--checkpoint", str(ckpt),
                 "--max-recording-gb", "-1"])
    assert code == 2 and "--max-recording-gb" in capsys.readouterr().err


def _rrd_entity_rows(path: Path, entity: str) -> int:
    """Rows logged to `entity` in an .rrd (its recording's chunks)."""
    import rerun as rr

    chunks = rr.chunk.RrdReader(str(path)).stream().to_chunks()
    return sum(c.num_rows for c in chunks if c.entity_path == f"/{entity}")


def test_a_size_limit_thins_then_stops_the_rrd(tmp_path):
    from eprecon.geometry.camera import Intrinsics
    from eprecon.geometry.mesh import Mesh
    from pipeline.messages import FrameMsg
    from pipeline.record.rerun_sink import RerunSink

    path = tmp_path / "r.rrd"
    sink = RerunSink(path, max_bytes=400_000)
    rng = np.random.default_rng(0)
    k = Intrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)
    mesh = Mesh(rng.random((300, 3)), np.arange(300).reshape(100, 3), labels=np.full(300, 1))
    for i in range(80):
        noise = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)
        sink.log_frame(FrameMsg(i, i / 10, noise, k, np.eye(4)))
        sink.log_mesh(mesh, i, frame=i)
        sink.flush()
    assert sink.thinned_at_frame is not None and sink.stopped == "the 0.0004 GB limit"
    assert sink.stopped_at_frame > sink.thinned_at_frame
    sink.close()
    assert path.stat().st_size <= 400_000 + 64_000
    images = _rrd_entity_rows(path, paths.CAMERA_IMAGE)
    cameras = _rrd_entity_rows(path, paths.CAMERA)
    meshes = _rrd_entity_rows(path, paths.MESH)
    # Images stop at 80 %, cameras go on to the end, meshes thin to every 10th.
    assert 0 < images <= sink.thinned_at_frame + 1 < cameras < 2 * 80
    assert images < meshes < sink.stopped_at_frame + 1
    with pytest.raises(ValueError, match="max_bytes"):
        RerunSink(tmp_path / "bad.rrd", max_bytes=0)


def test_limit_notes_say_what_each_level_dropped(tmp_path):
    from pipeline.record.tee import Recorder

    notes = {}
    for level in ("full", "review"):
        rec = Recorder.open(tmp_path / level, rrd=False, level=level)
        rec.mcap.thinned_at_s = 12.5
        notes[level] = rec.limit_notes("recording")
        rec.close()
    assert notes["full"] == ["recording.mcap thinned from 12.50 s of the input (80 % of "
                             "--max-recording-gb): only what a person reviews from there; "
                             "replay covers the run up to there"]
    assert notes["review"] == ["recording.mcap thinned from 12.50 s of the input (80 % of "
                               "--max-recording-gb): no tensor hashes from there"]
