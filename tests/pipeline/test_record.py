"""Recording: .rrd readable, MCAP readable by mcap's own reader, tensors bit-exact with
checksums, and a killed run's MCAP readable up to its last flushed fragment."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eprecon.data.frames import DataError
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.volume import VoxelGrid
from pipeline.graph import Graph
from pipeline.messages import DepthPriorMsg, FrameMsg, payload_tensors
from pipeline.record import McapSink, Recorder, RerunSink, paths, read_tensors
from pipeline.record.mcap_read import (
    _decode_tensor_set,
    read_metadata,
    recorded_topics,
    recording_is_complete,
)
from pipeline.record.mcap_sink import build_tensor_messages, quaternion_xyzw
from pipeline.stages import CaptureStage, KeyframeStage, make_pose_stage
from tests.data import fixtures as fx

RERUN = Path(sys.executable).with_name("rerun")
K = Intrinsics(40.0, 41.0, 15.5, 11.5, 32, 24)


def _frame(i: int, posed: bool = True) -> FrameMsg:
    image = np.full((24, 32, 3), (i * 7) % 256, np.uint8)
    pose = np.eye(4) if posed else None
    if posed:
        pose[0, 3] = 0.1 * i
    return FrameMsg(i, i / 30.0, image, K, pose, f"frame {i}", i)


def _exact(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "f32": rng.normal(size=(3, 4, 5)).astype(np.float32),
        "f16": rng.normal(size=(7,)).astype(np.float16),
        "f64_big_endian": rng.normal(size=(2, 2)).astype(">f8"),
        "i64": rng.integers(-2**60, 2**60, size=(4,)),
        "u8": rng.integers(0, 255, size=(2, 3, 3), dtype=np.uint8),
        "bool": rng.random(9) > 0.5,
        "scalar": np.float64(3.25),
        "empty": np.zeros((0, 3), np.int32),
        "strided": np.arange(24, dtype=np.int16).reshape(4, 6)[:, ::2],
    }


def test_tensors_round_trip_bit_exactly(tmp_path):
    rng = np.random.default_rng(0)
    sent = [_exact(rng) for _ in range(3)]
    sink = McapSink(tmp_path / "t.mcap")
    for i, tensors in enumerate(sent):
        sink.log_tensors("/eprecon/test/out", i, tensors, timestamp_s=i * 0.5)
    sink.close()
    got = read_tensors(tmp_path / "t.mcap")
    assert [(r.topic, r.index, r.kind, r.timestamp_s) for r in got] == [
        ("/eprecon/test/out", i, "fragment", i * 0.5) for i in range(3)]
    for tensors, record in zip(sent, got):
        assert list(record.tensors) == list(tensors)
        for name, arr in tensors.items():
            back = record.tensors[name]
            assert back.shape == np.shape(arr)
            assert back.dtype == np.asarray(arr).dtype.newbyteorder("<")
            assert np.array_equal(back, arr)
            assert back.tobytes() == np.ascontiguousarray(arr).astype(back.dtype).tobytes()
    with pytest.raises(TypeError, match="only numeric"):
        McapSink(tmp_path / "u.mcap").log_tensors("/x", 0, {"s": np.array(["a"])})


def test_checksum_mismatch_is_reported(tmp_path):
    _, tensor_set = build_tensor_messages()
    msg = tensor_set(index=4, kind="fragment", timestamp_s=0.0)
    data = np.arange(4, dtype=np.float32).tobytes()
    msg.tensors.add(name="x", dtype="<f4", shape=[4], data=data,
                    sha256=hashlib.sha256(data[:-1]).hexdigest())
    with pytest.raises(DataError, match=r"fragment 4, tensor 'x' fails its sha256 check"):
        _decode_tensor_set(tmp_path / "r.mcap", "/eprecon/x/out", msg)


def test_mcap_opens_with_mcap_reader_and_foxglove_schemas(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    rng = np.random.default_rng(2)
    sink = McapSink(tmp_path / "r.mcap")
    for i in range(3):
        sink.log_frame(_frame(i, posed=i > 0))
    grid = VoxelGrid((0.0, 0.0, -0.2), 0.04, (96, 96, 96))
    sink.log_fbv(0, grid, timestamp_s=0.1)
    sink.log_voxels(0, "occupancy", rng.random((50, 3)), values=rng.random(50),
                    class_ids=np.full(50, 5), timestamp_s=0.1)
    mesh = Mesh(rng.random((9, 3)), np.arange(9).reshape(3, 3), labels=np.full(9, 1))
    sink.log_mesh(mesh, 0, timestamp_s=0.1)
    sink.log_boxes(0, np.zeros((2, 3)), np.ones((2, 3)), class_ids=[5, 7], timestamp_s=0.1)
    sink.log_summary("pose", {"scale": 1.0})
    sink.close()
    assert recording_is_complete(tmp_path / "r.mcap")
    with open(tmp_path / "r.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name
                   for c in summary.channels.values()}
        decoded = list(reader.iter_decoded_messages())
    assert schemas == {
        paths.TOPIC_IMAGE: "foxglove.CompressedImage",
        paths.TOPIC_CALIBRATION: "foxglove.CameraCalibration",
        paths.TOPIC_TF: "foxglove.FrameTransform",
        paths.TOPIC_FBV: "foxglove.SceneUpdate",
        paths.voxel_topic("occupancy"): "foxglove.PointCloud",
        paths.TOPIC_MESH: "foxglove.SceneUpdate",
        paths.TOPIC_BOXES: "foxglove.SceneUpdate"}
    assert summary.chunk_indexes  # chunked and indexed
    by_topic = {}
    for d in decoded:
        by_topic.setdefault(d.channel.topic, []).append(d.decoded_message)
    image = by_topic[paths.TOPIC_IMAGE][1]
    assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8"
    calib = by_topic[paths.TOPIC_CALIBRATION][0]
    assert list(calib.K) == [40.0, 0.0, 15.5, 0.0, 41.0, 11.5, 0.0, 0.0, 1.0]
    tf = by_topic[paths.TOPIC_TF][1]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera")
    assert abs(tf.translation.x - 0.2) < 1e-12
    cloud = by_topic[paths.voxel_topic("occupancy")][0]
    assert len(cloud.data) == 50 * cloud.point_stride
    assert [f.name for f in cloud.fields][:3] == ["x", "y", "z"]
    tri = by_topic[paths.TOPIC_MESH][0].entities[0].triangles[0]
    assert len(tri.points) == 9 and list(tri.indices) == list(range(9))
    assert read_metadata(tmp_path / "r.mcap") == {"pose": {"scale": "1.0"},
                                                   "eprecon_recording": {"format": "1"}}


def test_quaternion_of_rotation():
    from eprecon.data.readers import z_up_from_axis

    for axis in ("+x", "-x", "+y", "-y", "-z"):
        r = z_up_from_axis(axis)[:3, :3]
        x, y, z, w = quaternion_xyzw(r)
        back = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(back, r, atol=1e-12)


def test_killed_run_is_readable_up_to_the_last_flushed_fragment(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "run.mcap"
    sink = McapSink(path, chunk_size=1 << 30)  # chunks close at flushes only
    sent = {}
    sizes = []
    for fragment in range(3):
        sent[fragment] = {"tsdf": rng.normal(size=(16, 16, 16)).astype(np.float32)}
        sink.log_tensors("/eprecon/recon/out", fragment, sent[fragment])
        sink.log_frame(_frame(fragment))
        sink.flush()
        sizes.append(path.stat().st_size)
    # Fragment 3 is being written when the process dies: in memory, not flushed.
    sink.log_tensors("/eprecon/recon/out", 3, {"tsdf": np.zeros((16, 16, 16), np.float32)})
    data = path.read_bytes()
    assert len(data) == sizes[-1]
    assert not recording_is_complete(path)
    # Any cut after the last flush keeps fragments 0..2; a cut inside a later chunk (as
    # when the kill comes mid-write) loses only that chunk.
    for cut, expect in ((len(data), 3), (sizes[1] + 1000, 2), (sizes[0] + 17, 1)):
        copy = tmp_path / f"cut{cut}.mcap"
        copy.write_bytes(data[:cut])
        got = read_tensors(copy, "/eprecon/recon/out")
        assert [r.index for r in got] == list(range(expect))
        for r in got:
            assert np.array_equal(r.tensors["tsdf"], sent[r.index]["tsdf"])
        assert paths.TOPIC_IMAGE in recorded_topics(copy)
    sink.close()
    assert [r.index for r in read_tensors(path, "/eprecon/recon/out")] == [0, 1, 2, 3]


def test_a_really_killed_process_leaves_a_readable_file(tmp_path):
    script = (
        "import os, sys, numpy as np\n"
        "from pipeline.record import McapSink\n"
        f"sink = McapSink({str(tmp_path / 'k.mcap')!r})\n"
        "for i in range(2):\n"
        "    sink.log_tensors('/eprecon/x/out', i, {'v': np.full(5, i, np.int32)})\n"
        "    sink.flush()\n"
        "sink.log_tensors('/eprecon/x/out', 2, {'v': np.zeros(5, np.int32)})\n"
        "os._exit(9)\n")
    proc = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).parents[2],
                          capture_output=True, timeout=60)
    assert proc.returncode == 9, proc.stderr
    got = read_tensors(tmp_path / "k.mcap")
    assert [(r.index, r.tensors["v"].tolist()) for r in got] == [(0, [0] * 5), (1, [1] * 5)]


def test_payload_tensors_flatten_model_outputs():
    import torch

    payload = {"occupancy": torch.ones(2, 3), "levels": [np.zeros(2), np.ones(1)],
               "score": 0.5, "name": "ignored", "grid": None}
    t = DepthPriorMsg(3, 0.1, payload).tensors()
    assert sorted(t) == ["levels/0", "levels/1", "occupancy", "score"]
    assert t["occupancy"].dtype == np.float32 and t["score"].shape == ()
    assert payload_tensors(None) == {}


def _rrd_summary(path: Path) -> str:
    import rerun as rr

    return str(rr.chunk.RrdReader(str(path)).stream().collect().summary())


def test_rrd_writes_a_chunk_per_entity_and_flush_not_per_batcher_tick(tmp_path):
    """Rerun holds an entry per chunk written until the file closes: rows logged between
    two flushes go out as one chunk per entity, however long apart they came."""
    import time

    import rerun as rr

    path = tmp_path / "t.rrd"
    sink = RerunSink(path, recording_id="ticks")
    for i in range(24):
        sink.log_latency("pose", float(i), frame=i)
        time.sleep(0.025)  # 0.6 s between flushes: three of Rerun's default ticks
        if i in (11, 23):
            sink.flush()
    sink.close()
    chunks = [c for c in rr.chunk.RrdReader(str(path)).stream().to_chunks()
              if c.entity_path == "/" + paths.perf_entity("pose")]
    assert [c.num_rows for c in chunks] == [12, 12]


def test_rrd_is_written_and_readable(tmp_path):
    rng = np.random.default_rng(3)
    sink = RerunSink(tmp_path / "r.rrd", recording_id="test-run-1")
    assert sink.recording_id == "test-run-1"
    for i in range(3):
        sink.log_frame(_frame(i, posed=i > 0))
        sink.log_latency("pose", 1.0 + i, frame=i)
    grid = VoxelGrid((0.0, 0.0, -0.2), 0.04, (96, 96, 96))
    sink.log_fbv(0, grid, frame=2)
    sink.log_voxels(0, "occupancy", rng.random((20, 3)), values=rng.random(20), frame=2)
    sink.log_voxels(0, "semantic", rng.random((20, 3)), class_ids=np.full(20, 5), frame=2)
    mesh = Mesh(rng.random((9, 3)), np.arange(9).reshape(3, 3), labels=np.full(9, 1))
    sink.log_mesh(mesh, 0, frame=2)
    sink.log_mesh(Mesh.empty(), 1)
    sink.log_boxes(0, np.zeros((2, 3)), np.ones((2, 3)), class_ids=[5, 7], instance_ids=[1, 2])
    sink.log_id_changes(0, [], [])  # nothing changed: nothing logged
    sink.log_id_changes(1, [(3, 1)], [(1, 4)])
    sink.log_latency("recon", 250.0, fragment=0)
    sink.log_summary("pose", {"scale_from": "camera height"})
    sink.close()
    sink.close()  # idempotent
    text = _rrd_summary(tmp_path / "r.rrd")
    for entity in (paths.CAMERA, paths.CAMERA_IMAGE, paths.CAMERA_PATH, paths.FBV,
                   paths.MESH, paths.BOXES, paths.ID_CHANGES,
                   paths.voxel_entity("occupancy"), paths.perf_entity("pose"),
                   paths.perf_entity("recon"), paths.summary_entity("pose")):
        assert f"/{entity} " in text, entity
    assert "AnnotationContext" in text and "Pinhole" in text and "Transform3D" in text
    assert "log_time" not in text
    if RERUN.exists():
        proc = subprocess.run([str(RERUN), "rrd", "verify", str(tmp_path / "r.rrd")],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr


def _blueprint_rows(path: Path) -> dict[str, dict[str, list]]:
    """The .rrd's one blueprint store: entity path -> component column -> values."""
    import rerun as rr

    reader = rr.chunk.RrdReader(str(path))
    stores = reader.blueprints()
    assert [s.application_id for s in stores] == [paths.APP_ID]
    rows: dict[str, dict[str, list]] = {}
    for chunk in reader.stream(store=stores[0]).to_chunks():
        batch = chunk.to_record_batch()
        cols = rows.setdefault(str(chunk.entity_path).lstrip("/"), {})
        for i, field in enumerate(batch.schema):
            if ":" in field.name:  # components ("Archetype:field"), not index columns
                cols.setdefault(field.name, []).extend(batch.column(i).to_pylist())
    return rows


def _views(rows: dict[str, dict[str, list]]) -> dict[str, dict[str, object]]:
    """View kind ("3D", "2D", "TimeSeries") -> {"path", "origin", "query", "hidden"}, where
    hidden maps every entity with a visibility override to whether it is hidden."""
    out = {}
    for path, cols in rows.items():
        kinds = cols.get("ViewBlueprint:class_identifier")
        if not kinds:
            continue
        prefix = f"{path}/ViewContents/overrides/"
        hidden = {k[len(prefix):-len("/visualizers")]: not v["EntityBehavior:visible"][0][0]
                  for k, v in rows.items()
                  if k.startswith(prefix) and "EntityBehavior:visible" in v}
        out[kinds[0][0]] = {"path": path, "origin": cols["ViewBlueprint:space_origin"][0][0],
                            "query": rows[f"{path}/ViewContents"]["ViewContents:query"][0],
                            "hidden": hidden}
    return out


def _shown_in(view: dict[str, object], entity: str) -> bool:
    """Whether `entity` is drawn by default in `view`: under its origin (the queries are
    `$origin/**`) and not under a hidden override (the nearest overridden ancestor,
    itself included, decides, as the viewer propagates visibility down the tree)."""
    assert view["query"] == ["$origin/**"]
    if entity != view["origin"] and not entity.startswith(f"{view['origin']}/"):
        return False
    parts = entity.split("/")
    for n in range(len(parts), 0, -1):
        hidden = view["hidden"].get("/".join(parts[:n]))
        if hidden is not None:
            return not hidden
    return True


def _record_short_run(tmp_path: Path, n: int = 6) -> Path:
    """The .rrd of capture -> pose -> keyframes on an n-frame ScanNet fixture."""
    scene = fx.make_scannet(tmp_path, n=n)
    recorder = Recorder.open(tmp_path / "run", mcap=False, recording_id="short-run")
    capture = CaptureStage(scene, recorder=recorder)
    pose = make_pose_stage(capture, recorder=recorder)
    keyframes = KeyframeStage(recorder=recorder, fragment_size=3)
    Graph([capture, pose, keyframes], observer=recorder).run(sync=True)
    recorder.close()
    return tmp_path / "run" / "recording.rrd"


def _entity_rows(path: Path, entity: str, component: str) -> dict[int, object]:
    """Frame index -> the value of `component` (e.g. "LineStrips3D:strips") logged on
    `entity` at that frame, from the .rrd's recording."""
    import rerun as rr

    out = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        if str(chunk.entity_path).lstrip("/") != entity:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        frames = batch.column(paths.TIMELINE_FRAME).to_pylist()
        for frame, value in zip(frames, batch.column(component).to_pylist()):
            assert frame not in out, f"{entity} logged twice at frame {frame}"
            out[frame] = value
    return out


def _camera_path(path: Path) -> dict[int, np.ndarray]:
    """Frame index -> (N, 3) camera path logged at that frame (one strip each)."""
    rows = _entity_rows(path, paths.CAMERA_PATH, "LineStrips3D:strips")
    out = {}
    for frame, strips in rows.items():
        (strip,) = strips
        out[frame] = np.asarray(strip, dtype=np.float64).reshape(-1, 3)
    return out


def test_a_run_records_the_default_blueprint(tmp_path):
    import rerun as rr

    rows = _blueprint_rows(_record_short_run(tmp_path))
    views = _views(rows)
    assert set(views) == {"3D", "2D", "TimeSeries"}
    scene_3d, image_2d, latency = views["3D"], views["2D"], views["TimeSeries"]
    # The 3D view: the labelled mesh, the camera path and the camera with its image
    # shown; every voxel set, the FBV and the instance boxes logged under it but hidden.
    for entity in (paths.MESH, paths.CAMERA_PATH, paths.CAMERA, paths.CAMERA_IMAGE):
        assert _shown_in(scene_3d, entity), entity
    for entity in (paths.voxel_entity("tsdf_4cm"), paths.voxel_entity("depth_prior"),
                   paths.voxel_entity("panoptic"), paths.FBV, paths.BOXES):
        assert not _shown_in(scene_3d, entity), entity
    assert set(scene_3d["hidden"]) == set(paths.HIDDEN_IN_3D)
    # The mesh's back faces are culled, so the path inside a room shows from outside.
    mesh_prefix = f"{scene_3d['path']}/ViewContents/overrides/{paths.MESH}/visualizers/"
    faces = [cols["Mesh3D:face_rendering"] for path, cols in rows.items()
             if path.startswith(mesh_prefix) and "Mesh3D:face_rendering" in cols]
    assert faces == [[[rr.components.MeshFaceRendering.Front.value]]]
    assert _shown_in(image_2d, paths.CAMERA_IMAGE) and not _shown_in(image_2d, paths.MESH)
    # Not under the camera, whose Transform3D would carry the path along with it.
    assert not _shown_in(image_2d, paths.CAMERA_PATH)
    assert _shown_in(latency, paths.perf_entity("pose"))
    assert not _shown_in(latency, paths.MESH)
    # Tabs: the first (active) holds the 3D and the 2D view, the second the plots.
    (tabs,) = [c for c in rows.values() if c.get("ContainerBlueprint:container_kind",
                                                   [[None]])[0][0] == 1]
    first, second = tabs["ContainerBlueprint:contents"][0]
    assert tabs["ContainerBlueprint:active_tab"][0][0] == first
    assert rows[first]["ContainerBlueprint:contents"][0] == [scene_3d["path"],
                                                             image_2d["path"]]
    assert second == latency["path"]
    assert rows["time_panel"]["TimePanelBlueprint:timeline"] == [[paths.TIMELINE_FRAME]]


def test_a_short_run_records_the_camera_path_so_far(tmp_path):
    rrd = _record_short_run(tmp_path, n=6)
    path = _camera_path(rrd)
    translations = _entity_rows(rrd, paths.CAMERA, "Transform3D:translation")
    # Every frame of the fixture is posed: at frame k the path holds the camera centres of
    # frames 0..k, where the camera's own transform put them.
    assert sorted(path) == sorted(translations) == list(range(6))
    for k, points in path.items():
        expect = np.array([translations[i][0] for i in range(k + 1)])
        np.testing.assert_allclose(points, expect, atol=1e-6)
    assert np.ptp(path[5][:, 0]) > 0.4  # the fixture's camera slides 0.1 m a frame along x


def test_the_camera_path_skips_unposed_frames_and_is_thinned_past_its_limit(tmp_path):
    import rerun as rr

    from pipeline.record.rerun_writer import CAMERA_PATH_COLOR, CAMERA_PATH_RADIUS_UI

    sink = RerunSink(tmp_path / "p.rrd", recording_id="path", camera_path_max_points=4)
    for i in range(15):
        sink.log_frame(_frame(i, posed=i not in (0, 3)))
    sink.close()
    path = _camera_path(tmp_path / "p.rrd")
    # Posed frames 0..3 (frames 1, 2, 4, 5) fill the path; the 4th (frame 6) halves it
    # to posed frames 0, 2, 4 with stride 2, the 8th (frame 10) to 0, 4, 8 with stride
    # 4; then only the 12th (frame 14) is added. Frames not kept log no path.
    kept = {1: [1], 2: [1, 2], 4: [1, 2, 4], 5: [1, 2, 4, 5], 6: [1, 4, 6],
            8: [1, 4, 6, 8], 10: [1, 6, 10], 14: [1, 6, 10, 14]}
    assert sorted(path) == sorted(kept)
    for frame, frames in kept.items():
        np.testing.assert_allclose(path[frame][:, 0], [0.1 * i for i in frames], atol=1e-6)
    assert sink.camera_path.stride == 4
    colors = _entity_rows(tmp_path / "p.rrd", paths.CAMERA_PATH, "LineStrips3D:colors")
    radii = _entity_rows(tmp_path / "p.rrd", paths.CAMERA_PATH, "LineStrips3D:radii")
    r, g, b = CAMERA_PATH_COLOR
    assert all(c == [(r << 24) | (g << 16) | (b << 8) | 0xFF] for c in colors.values())
    # Negative radii are UI points (a constant width on screen), not metres.
    assert all(v == [rr.Radius.ui_points(CAMERA_PATH_RADIUS_UI)] for v in radii.values())


def test_a_callers_stream_gets_the_blueprint_too(tmp_path):
    import rerun as rr

    stream = rr.RecordingStream(paths.APP_ID, recording_id="callers-stream")
    stream.save(tmp_path / "own.rrd")
    sink = RerunSink(None, stream=stream)
    sink.log_voxels(0, "occupancy", np.zeros((4, 3)))
    sink.close()
    views = _views(_blueprint_rows(tmp_path / "own.rrd"))
    assert not _shown_in(views["3D"], paths.voxel_entity("occupancy"))
    assert _shown_in(views["3D"], paths.MESH)


@pytest.mark.skipif(not RERUN.exists(), reason="the rerun CLI is not installed")
def test_sync_and_threaded_runs_record_the_same(tmp_path):
    scene = fx.make_scannet(tmp_path, n=24)
    runs = {}
    for sync in (True, False):
        out = tmp_path / ("sync" if sync else "threaded")
        recorder = Recorder.open(out, recording_id=f"run-{sync}")
        capture = CaptureStage(scene, recorder=recorder)
        pose = make_pose_stage(capture, recorder=recorder)
        keyframes = KeyframeStage(recorder=recorder, fragment_size=3)
        result = Graph([capture, pose, keyframes], observer=recorder).run(sync=sync)
        recorder.close()
        runs[sync] = (out, result)
    assert len(runs[True][1].outputs) == len(runs[False][1].outputs) >= 2
    meta = read_metadata(runs[False][0] / "recording.mcap")
    assert meta["capture"]["up_axis"] == "+z" and meta["pose"]["method"] == "dataset"
    assert "24 frames read" in meta["capture_end"]["summary"]
    # MCAP: the same tensors on every topic, in the same order per topic.
    a = read_tensors(runs[True][0] / "recording.mcap")
    b = read_tensors(runs[False][0] / "recording.mcap")
    key = lambda r: (r.topic, r.index)  # noqa: E731
    assert sorted(map(key, a)) == sorted(map(key, b))
    b_by = {key(r): r for r in b}
    for r in a:
        other = b_by[key(r)]
        assert all(np.array_equal(v, other.tensors[n]) for n, v in r.tensors.items())
    # Rerun: equal once the timings are dropped and Rerun's time-based chunking evened out.
    drop = [arg for stage in ("capture", "pose", "keyframes") for what in ("process_ms",
            "wait_ms") for arg in ("--drop-entity", f"/{paths.perf_entity(stage, what)}")]
    canon = []
    for sync in (True, False):
        src = runs[sync][0] / "recording.rrd"
        filtered = src.with_name("filtered.rrd")
        optimized = src.with_name("optimized.rrd")
        subprocess.run([str(RERUN), "rrd", "filter", *drop, str(src), "-o", str(filtered)],
                       check=True, capture_output=True, timeout=120)
        subprocess.run([str(RERUN), "rrd", "optimize", str(filtered), "-o", str(optimized)],
                       check=True, capture_output=True, timeout=120)
        canon.append(optimized)
    proc = subprocess.run([str(RERUN), "rrd", "compare", "--unordered", *map(str, canon)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_recorder_flushes_when_the_last_stage_finishes_a_fragment(tmp_path):
    recorder = Recorder.open(tmp_path, rrd=False)
    recorder.log_tensors("/eprecon/recon/out", 0, {"x": np.ones(3)})
    recorder.on_fragment_done(0)
    snapshot = tmp_path / "snap.mcap"
    shutil.copy(tmp_path / "recording.mcap", snapshot)
    assert [r.index for r in read_tensors(snapshot)] == [0]
    recorder.close()
    recorder.close()
    assert Recorder().enabled is False
    Recorder().log_frame(_frame(0))  # no sinks: a no-op


def test_numpy_encoded_mesh_update_equals_the_object_built_message():
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive

    from pipeline.record.mcap_sink import _identity_pose, _timestamp, encode_mesh_update

    g = np.random.default_rng(0)
    v = g.normal(size=(50, 3))
    v[3] = 0.0  # zeros are omitted by protobuf's own encoder; both must parse the same
    rgb = g.integers(0, 256, (50, 3)).astype(np.uint8)
    faces = g.integers(0, 50, (30, 3))
    entity = SceneEntity(timestamp=_timestamp(1.5), frame_id="world", id="mesh")
    fast = SceneUpdate.FromString(encode_mesh_update(entity, v, rgb, faces))
    rgbf = rgb.astype(np.float64) / 255.0
    slow_entity = SceneEntity(timestamp=_timestamp(1.5), frame_id="world", id="mesh",
                              triangles=[TriangleListPrimitive(
                                  pose=_identity_pose(),
                                  points=[Point3(x=a, y=b, z=c) for a, b, c in v.tolist()],
                                  colors=[Color(r=r, g=gg, b=b, a=1.0)
                                          for r, gg, b in rgbf.tolist()],
                                  indices=faces.reshape(-1).tolist())])
    assert fast == SceneUpdate(entities=[slow_entity])
    empty = SceneUpdate.FromString(encode_mesh_update(entity, np.zeros((0, 3)),
                                                      np.zeros((0, 3), np.uint8),
                                                      np.zeros((0, 3), np.int64)))
    assert len(empty.entities[0].triangles[0].points) == 0


def _chunk_offsets(path: Path) -> list[int]:
    """Byte offsets of the chunk records of an MCAP file (a scan of the record headers)."""
    import struct

    data = path.read_bytes()
    pos, out = 8, []  # after the magic
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:  # Chunk
            out.append(pos)
        if opcode == 0x02:  # Footer
            break
        pos += 9 + length
    return out


@pytest.mark.parametrize("damage", ["header zeroed", "data flipped"])
def test_a_damaged_chunk_is_a_corrupt_recording_not_a_short_one(tmp_path, damage):
    rng = np.random.default_rng(2)
    path = tmp_path / "run.mcap"
    sink = McapSink(path, chunk_size=1 << 30)
    for fragment in range(3):
        sink.log_tensors("/eprecon/recon/out", fragment,
                         {"tsdf": rng.normal(size=(8, 8, 8)).astype(np.float32)})
        sink.flush()
    sink.close()
    assert [r.index for r in read_tensors(path)] == [0, 1, 2]
    data = bytearray(path.read_bytes())
    second = _chunk_offsets(path)[1]
    if damage == "header zeroed":
        # Times, sizes, CRC and the compression name: MCAP reads a zero CRC as "none" and
        # an empty compression as "stored", so the zstd bytes would parse as records.
        data[second + 9:second + 9 + 40] = b"\x00" * 40
    else:
        data[second + 80] ^= 0xFF  # inside the compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(DataError, match="corrupt recording"):
        read_tensors(bad)


def test_instance_colours_are_one_per_id_and_the_same_every_time():
    from pipeline.record.rerun_sink import instance_colors

    a = instance_colors(np.array([1, 2, 3, 7]))
    assert a.shape == (4, 3) and a.dtype == np.uint8
    assert len({tuple(c) for c in a.tolist()}) == 4  # consecutive ids differ
    assert np.array_equal(instance_colors(np.array([7, 1])), a[[3, 0]])
    assert instance_colors(np.zeros(0, np.int64)).shape == (0, 3)
