"""`eprecon run` end to end: outputs, sync = threaded, replay, Ctrl-C, stage failures and
every kind of bad input (one line naming the file, non-zero exit, nothing overwritten)."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from eprecon.data.readers import open_sequence
from eprecon.geometry.mvs import MvsConfig
from eprecon.geometry.ply import read_ply
from pipeline.cli import main
from pipeline.record import paths, read_tensors, recording_is_complete
from pipeline.stages.fusion import FusionStage
from pipeline.stages.model import ReconStage
from tests.pipeline.test_model_stages import make_scene, tiny_network

STAGES = ("capture", "pose", "keyframes", "depth_prior", "recon", "panoptic", "fusion")
SUMMARY_KEYS = ("frames", "keyframes", "fragments", "skipped_frames", "pose_source", "scale",
                "wall_s", "keyframes_per_s", "peak_rss_mb", "stages")
SENTINEL = b"ply\nformat ascii 1.0\ncomment an earlier run's mesh\nend_header\n"


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return make_scene(tmp_path_factory.mktemp("scene"))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    from eprecon.model.checkpoint import save_checkpoint

    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    net = tiny_network()
    save_checkpoint(path, net, net.config)
    return path


@pytest.fixture(scope="module")
def runs(scene, checkpoint, tmp_path_factory) -> dict[str, Path]:
    """The scene run threaded and sync (module-wide: several tests read the outputs)."""
    out = {}
    for mode in ("threaded", "sync"):
        folder = tmp_path_factory.mktemp(mode)
        args = ["run", str(scene), "--out", str(folder), "--checkpoint", str(checkpoint),
                "--record", "full"]
        assert main(args + (["--sync"] if mode == "sync" else [])) == 0
        out[mode] = folder
    return out


def _run(capsys, *args: str) -> tuple[int, str, str]:
    # Full recordings: these tests read the stages' exact tensors.
    extra = [] if "--record" in args else ["--record", "full"]
    code = main(["run", *map(str, args), *extra])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _summary(folder: Path) -> dict:
    return json.loads((folder / "summary.json").read_text())


# --------------------------------------------------------------------------- outputs


def test_sync_and_threaded_runs_give_identical_outputs(runs):
    a, b = runs["threaded"], runs["sync"]
    ma, mb = read_ply(a / "mesh.ply"), read_ply(b / "mesh.ply")
    for name in ("vertices", "faces", "labels", "instances"):
        assert np.array_equal(getattr(ma, name), getattr(mb, name)), name
    for name in ("instances.json", "poses.txt"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    sa, sb = _summary(a), _summary(b)
    for key in ("frames", "posed_frames", "keyframes", "fragments", "skipped_frames",
                "mesh", "instances", "scene_voxels", "pose_source", "scale"):
        assert sa[key] == sb[key], key
    assert sa["mode"] == "threaded" and sb["mode"] == "sync"
    assert sa["model_stages"] == "one at a time"   # the shared gate is the default
    for f in sorted((a / "scannet").rglob("*.txt")):
        assert f.read_bytes() == (b / f.relative_to(a)).read_bytes(), f
    # The recordings hold the same exact tensors (timings live only in the .rrd); threads
    # interleave the topics differently in the file.
    ta, tb = (sorted(read_tensors(f / "recording.mcap"), key=lambda r: (r.topic, r.index))
              for f in (a, b))
    assert [(r.topic, r.index) for r in ta] == [(r.topic, r.index) for r in tb]
    for ra, rb in zip(ta, tb):
        assert ra.tensors.keys() == rb.tensors.keys()
        assert all(np.array_equal(ra.tensors[k], rb.tensors[k]) for k in ra.tensors), ra.topic


def test_a_threaded_run_gives_each_stage_thread_half_the_threads(runs, scene, checkpoint,
                                                                 tmp_path):
    """Two lanes compute at once, so each stage thread gets half of --threads: a threaded
    run at 2n threads gives exactly the outputs of the `runs` fixture's sync run at n
    (the tests' torch threads)."""
    import torch

    from eprecon.machine import cpu_kernels

    n = torch.get_num_threads()
    folder = tmp_path / "double"
    assert main(["run", str(scene), "--out", str(folder), "--checkpoint", str(checkpoint),
                 "--record", "full", "--no-rrd", "--threads", str(2 * n)]) == 0
    double, sync = _summary(folder), _summary(runs["sync"])
    assert (double["threads"], double["stage_threads"]) == (2 * n, n)
    assert double["cpu_kernels"] == cpu_kernels()   # what replay compares runs by
    assert (sync["threads"], sync["stage_threads"]) == (n, None)
    assert _summary(runs["threaded"])["stage_threads"] == max(1, n // 2)
    ma, mb = read_ply(folder / "mesh.ply"), read_ply(runs["sync"] / "mesh.ply")
    for name in ("vertices", "faces", "labels", "instances"):
        assert np.array_equal(getattr(ma, name), getattr(mb, name)), name
    assert torch.get_num_threads() == n   # the run restores the caller's setting
    # Its recording replays bit for bit, at the threads its stages computed with.
    report = tmp_path / "replay.json"
    assert main(["replay", str(folder / "recording.mcap"), "--report", str(report)]) == 0
    assert json.loads(report.read_text())["settings"]["threads"] == n


def test_every_output_exists_and_parses(runs, scene):
    import rerun as rr

    out = runs["threaded"]
    s = _summary(out)
    assert set(SUMMARY_KEYS) <= set(s)
    assert s["frames"] == 60 and s["keyframes"] == 15 and s["fragments"] == 2
    assert s["skipped_frames"] == 0 and s["pose_source"] == "dataset" and s["scale"] == 1.0
    assert s["wall_s"] > 0 and s["keyframes_per_s"] > 0 and s["peak_rss_mb"] > 0
    assert list(s["stages"]) == list(STAGES)
    for name, t in s["stages"].items():
        assert 0 <= t["p50_ms"] <= t["p95_ms"] <= t["max_ms"], name
    assert s["stages"]["capture"]["calls"] == 60 and s["stages"]["recon"]["calls"] == 2

    mesh = read_ply(out / "mesh.ply")
    assert mesh.num_faces > 0 and mesh.labels is not None and mesh.instances is not None
    instances = json.loads((out / "instances.json").read_text())
    assert instances and all(set(i) == {"id", "label", "score"} for i in instances)
    assert set(np.unique(mesh.instances[mesh.instances > 0])) <= {i["id"] for i in instances}

    lines = (out / "poses.txt").read_text().splitlines()
    assert len(lines) == s["posed_frames"] == 60
    truth = open_sequence(scene, load_depth=False, load_labels=False).poses
    for line in lines:
        values = line.split()
        assert len(values) == 17
        k = int(values[0])
        assert np.array_equal(np.array(values[1:], dtype=np.float64).reshape(4, 4), truth[k])

    # The ScanNet export labels every vertex of the scene's own mesh.
    gt = read_ply(next(scene.glob("*_vh_clean_2.labels.ply")))
    sem = (out / "scannet" / "semantic" / f"{scene.name}.txt").read_text().split()
    assert len(sem) == gt.num_vertices
    assert (out / "scannet" / "instance" / f"{scene.name}.txt").is_file()

    rrd = out / "recording.rrd"
    assert rrd.stat().st_size > 0 and rrd.read_bytes()[:4] == b"RRF2"
    text = str(rr.chunk.RrdReader(str(rrd)).stream().collect().summary())
    for entity in (paths.MESH, paths.BOXES, paths.voxel_entity("depth_prior"),
                   paths.voxel_entity("tsdf_4cm"), paths.voxel_entity("panoptic"),
                   paths.perf_entity("recon")):
        assert f"/{entity} " in text, entity
    mcap = out / "recording.mcap"
    assert recording_is_complete(mcap)
    for stage in STAGES:
        records = read_tensors(mcap, paths.tensor_topic(stage))
        assert records, stage
    # Nothing left behind: no staging folder, no partial recording.
    assert sorted(p.name for p in out.iterdir()) == [
        "instances.json", "mesh.ply", "poses.txt", "recording.mcap", "recording.rrd",
        "scannet", "summary.json"]


def test_a_recording_replays_as_input_to_the_same_result(runs, checkpoint, tmp_path, capsys):
    first = runs["threaded"]
    code, _, err = _run(capsys, first / "recording.mcap", "--out", tmp_path, "--checkpoint",
                        checkpoint, "--no-rrd", "--sync")
    assert code == 0, err
    a, b = read_ply(first / "mesh.ply"), read_ply(tmp_path / "mesh.ply")
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.labels, b.labels)
    assert _summary(tmp_path)["input_kind"] == "mcap"
    assert not (tmp_path / "recording.rrd").exists()


def test_video_with_pose_file_and_intrinsics(scene, checkpoint, tmp_path, capsys):
    reader = open_sequence(scene, load_depth=False, load_labels=False)
    poses = tmp_path / "poses.txt"
    poses.write_text("".join(" ".join(repr(float(v)) for v in p.reshape(16)) + "\n"
                             for p in reader.poses))
    code, out, err = _run(capsys, scene / "video.mp4", "--out", tmp_path / "out", "--poses",
                          poses, "--intrinsics", scene / "intrinsic" / "intrinsic_color.txt",
                          "--checkpoint", checkpoint, "--no-mcap", "--threads", "1")
    assert code == 0, err
    s = _summary(tmp_path / "out")
    assert s["input_kind"] == "video" and s["pose_source"] == "file"
    assert s["frames"] == 60 and s["fragments"] == 2 and s["scannet_export"] is None
    assert "rerun " in out and not (tmp_path / "out" / "recording.mcap").exists()


def test_ctrl_c_drains_and_writes_the_scene_so_far(scene, checkpoint, tmp_path, capsys,
                                                   monkeypatch):
    process = FusionStage.process

    def interrupt_after_first(self, msg):
        out = process(self, msg)
        os.kill(os.getpid(), signal.SIGINT)  # what Ctrl-C does, after fragment 0
        return out

    monkeypatch.setattr(FusionStage, "process", interrupt_after_first)
    code, _, err = _run(capsys, scene, "--out", tmp_path, "--checkpoint", checkpoint,
                        "--sync")
    assert code == 130
    assert "interrupted" in err
    s = _summary(tmp_path)
    assert s["interrupted"] is True and 1 <= s["fragments"] and s["frames"] < 60
    assert read_ply(tmp_path / "mesh.ply").num_faces > 0
    assert recording_is_complete(tmp_path / "recording.mcap")


# --------------------------------------------------------------------------- failures


def _sentinel(out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    (out / "mesh.ply").write_bytes(SENTINEL)
    return out


def _assert_one_line_error(code: int, err: str, name: str) -> None:
    assert code != 0
    assert err.count("\n") == 1 and err.startswith("eprecon run: error: "), err
    assert name in err and "Traceback" not in err


def test_a_failing_stage_names_itself_and_leaves_the_outputs(scene, checkpoint, tmp_path,
                                                             capsys, monkeypatch):
    def boom(self, msg):
        raise RuntimeError("out of voxels")

    monkeypatch.setattr(ReconStage, "process", boom)
    out = _sentinel(tmp_path / "out")
    code, _, err = _run(capsys, scene, "--out", out, "--checkpoint", checkpoint)
    _assert_one_line_error(code, err, "stage 'recon' failed on fragment 0")
    assert "RuntimeError: out of voxels" in err
    assert (out / "mesh.ply").read_bytes() == SENTINEL
    # The partial recording is kept beside the earlier outputs, never in their place.
    assert sorted(p.name for p in out.iterdir()) == [
        "mesh.ply", "recording.partial.mcap", "recording.partial.rrd"]


def _pose_lines(scene: Path) -> list[str]:
    reader = open_sequence(scene, load_depth=False, load_labels=False)
    return [" ".join(repr(float(v)) for v in p.reshape(16)) for p in reader.poses]


def _bad_input(case: str, scene: Path, tmp: Path, checkpoint: Path) -> tuple[list, str]:
    """(arguments after `run`, the name the error must mention) for one bad input."""
    video = scene / "video.mp4"
    k = "80,80,79.5,59.5"
    if case == "missing input":
        return [tmp / "nope.mp4"], "nope.mp4"
    if case == "empty folder":
        (tmp / "empty").mkdir()
        return [tmp / "empty"], "empty"
    if case == "empty video":
        (tmp / "empty.mp4").write_bytes(b"")
        return [tmp / "empty.mp4", "--intrinsics", k], "empty.mp4"
    if case == "not a video":
        (tmp / "notes.mp4").write_text("these are not frames\n" * 50)
        return [tmp / "notes.mp4", "--intrinsics", k], "notes.mp4"
    if case == "truncated video":
        data = video.read_bytes()
        (tmp / "cut.mp4").write_bytes(data[: len(data) // 2])
        return [tmp / "cut.mp4", "--intrinsics", k], "cut.mp4"
    lines = _pose_lines(scene)
    if case in ("NaN pose", "non-rigid pose", "pose count"):
        if case == "NaN pose":
            lines[3] = " ".join(["nan", *lines[3].split()[1:]])
        elif case == "non-rigid pose":
            v = lines[4].split()
            v[0] = repr(float(v[0]) * 2.0)
            lines[4] = " ".join(v)
        else:
            lines = lines[:-1]
        (tmp / "poses.txt").write_text("\n".join(lines) + "\n")
        return [video, "--intrinsics", k, "--poses", tmp / "poses.txt"], "poses.txt"
    if case == "zero intrinsics":
        return [video, "--intrinsics", "0,0,79.5,59.5"], "0,0,79.5,59.5"
    if case == "missing intrinsics file":
        return [video, "--intrinsics", tmp / "K.txt"], "K.txt': no such file"
    if case == "negative intrinsics file":
        (tmp / "k.txt").write_text("-80 0 79.5\n0 80 59.5\n0 0 1\n")
        return [video, "--intrinsics", tmp / "k.txt"], "k.txt"
    if case == "output is a file":
        (tmp / "out.txt").write_text("a file")
        return [scene, "--out", tmp / "out.txt"], "out.txt"
    if case == "output under a file":
        (tmp / "blocker").write_text("a file")
        return [scene, "--out", tmp / "blocker" / "out"], "blocker"
    if case == "checkpoint not safetensors":
        (tmp / "w.safetensors").write_bytes(os.urandom(256))
        return [scene, "--checkpoint", tmp / "w.safetensors"], "w.safetensors"
    if case == "checkpoint not ours":
        import torch
        from safetensors.torch import save_file

        save_file({"weight": torch.zeros(3)}, str(tmp / "other.safetensors"))
        return [scene, "--checkpoint", tmp / "other.safetensors"], "other.safetensors"
    if case == "checkpoint missing":
        return [scene, "--checkpoint", tmp / "gone.safetensors"], "gone.safetensors"
    raise AssertionError(case)


@pytest.mark.parametrize("case", [
    "missing input", "empty folder", "empty video", "not a video", "truncated video",
    "NaN pose", "non-rigid pose", "pose count", "zero intrinsics",
    "missing intrinsics file", "negative intrinsics file", "output is a file",
    "output under a file",
    "checkpoint not safetensors", "checkpoint not ours", "checkpoint missing"])
def test_bad_input_is_one_line_and_overwrites_nothing(case, scene, checkpoint, tmp_path,
                                                      capsys):
    args, name = _bad_input(case, scene, tmp_path, checkpoint)
    out = _sentinel(tmp_path / "out")
    if "--out" not in args:
        args += ["--out", out]
    if "--checkpoint" not in args:
        args += ["--checkpoint", checkpoint]
    code, _, err = _run(capsys, *args)
    _assert_one_line_error(code, err, name)
    assert (out / "mesh.ply").read_bytes() == SENTINEL
    assert sorted(p.name for p in out.iterdir()) == ["mesh.ply"]


def test_missing_shipped_weights_are_named(scene, tmp_path, capsys, monkeypatch):
    import pipeline.run

    missing = tmp_path / "weights" / "eprecon_cpu.safetensors"
    monkeypatch.setattr(pipeline.run, "shipped_checkpoint", lambda: missing)
    code, _, err = _run(capsys, scene, "--out", tmp_path / "out")
    _assert_one_line_error(code, err, str(missing))
    assert "shipped weights" in err and "--checkpoint" in err
    assert not (tmp_path / "out").exists()


def test_default_checkpoint_is_in_the_repository():
    import pipeline
    from pipeline.run import shipped_checkpoint

    root = Path(pipeline.__file__).resolve().parent.parent
    assert shipped_checkpoint() == root / "weights" / "eprecon_cpu.safetensors"


def test_a_corrupt_image_is_skipped_counted_and_warned(scene, checkpoint, tmp_path, capsys):
    copy = tmp_path / scene.name
    shutil.copytree(scene, copy, ignore=shutil.ignore_patterns("video.mp4"))
    jpg = copy / "color" / "5.jpg"
    jpg.write_bytes(jpg.read_bytes()[:64])
    code, _, err = _run(capsys, copy, "--out", tmp_path / "out", "--checkpoint", checkpoint,
                        "--no-rrd", "--no-mcap", "--sync")
    assert code == 0, err
    assert "eprecon run: warning:" in err and "skipped 1" in err and "Traceback" not in err
    s = _summary(tmp_path / "out")
    assert s["skipped_frames"] == 1 and s["frames"] == 59
    assert s["skipped"] == {"unreadable colour image": 1}


def test_run_needs_input_and_out(capsys):
    assert main(["run"]) == 2
    assert "INPUT is required" in capsys.readouterr().err
    assert main(["run", "x"]) == 2
    assert "--out is required" in capsys.readouterr().err
    assert main(["run", "x", "--out", "y", "--threads", "0"]) == 2
    assert "--threads must be >= 1" in capsys.readouterr().err
    assert main(["run", "x", "--out", "y", "--scale", "-1"]) == 2
    assert "--scale must be positive" in capsys.readouterr().err


def test_demo_generates_runs_scores_and_says_where(checkpoint, tmp_path, capsys,
                                                   monkeypatch):
    import dataclasses

    import pipeline.demo

    @dataclasses.dataclass(frozen=True)
    class SmallDemo(pipeline.demo.DemoConfig):  # the demo's steps on a smaller walk
        frames: int = 24
        size: tuple[int, int] = (160, 120)

    monkeypatch.setattr(pipeline.demo, "DemoConfig", SmallDemo)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--checkpoint", str(checkpoint)]) == 0
    text = capsys.readouterr().out
    scene = out / "scene" / "scene0000_00"
    assert (scene / "scene.json").is_file() and (scene / "video.mp4").is_file()
    for name in ("mesh.ply", "instances.json", "summary.json", "metrics.json",
                 "metrics_seen.json", "recording.rrd", "recording.mcap"):
        assert (out / name).is_file(), name
    assert str(out) in text and f"rerun {out / 'recording.rrd'}" in text
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if "F-score" in line)
    assert lines[at].split() == ["protocol", "F-score", "Prec", "Rec", "mIoU", "AP50", "PQ"]
    assert lines[at + 1].split()[0] == "benchmark" and lines[at + 2].split()[0] == "seen"
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"fscore", "miou", "ap50", "pq"} <= set(metrics)
    assert metrics["protocol"] == "benchmark"
    seen = json.loads((out / "metrics_seen.json").read_text())
    assert seen["protocol"] == "seen" and seen["fscore"] == metrics["fscore"]


def test_demo_without_shipped_weights_fails_before_generating(tmp_path, capsys, monkeypatch):
    import pipeline.demo

    monkeypatch.setattr(pipeline.demo, "shipped_checkpoint", lambda: tmp_path / "none")
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not available yet" in err and "none" in err
    assert not (tmp_path / "demo").exists()


def test_sensor_depth_run_uses_the_depth_images_and_replays_bit_for_bit(
        runs, scene, checkpoint, tmp_path, capsys):
    from pipeline.record import paths, read_tensors

    out = tmp_path / "rgbd"
    code, _, err = _run(capsys, scene, "--out", out, "--checkpoint", checkpoint,
                        "--sensor-depth", "--no-rrd", "--sync", "--threads", "1")
    assert code == 0, err
    assert _summary(out)["sensor_depth"] is True
    assert _summary(runs["sync"]).get("sensor_depth") is False
    prior = next(iter(read_tensors(out / "recording.mcap", paths.tensor_topic("depth_prior"))))
    depth = prior.tensors["input/depth_m"]
    assert depth.ndim == 4 and float(depth.max()) > 0.1
    # The sensor's depth reached the levels: the reconstruction differs from monocular.
    rgbd = read_tensors(out / "recording.mcap", paths.tensor_topic("recon"))
    mono = read_tensors(runs["sync"] / "recording.mcap", paths.tensor_topic("recon"))
    a, b = next(iter(rgbd)).tensors, next(iter(mono)).tensors
    assert not np.array_equal(a["depth_m"], b["depth_m"])
    code, rep, err = _run_cmd(capsys, "replay", out / "recording.mcap", "--report",
                              tmp_path / "replay.json")
    assert code == 0, rep + err


def test_monocular_runs_sweep_the_keyframes_depth_unless_no_mvs(
        runs, scene, checkpoint, tmp_path, capsys):
    # The default run: every keyframe window carries the plane sweep's depth maps, and
    # the recording replays bit for bit with the run's settings (run_config's mvs).
    assert _summary(runs["sync"])["mvs"] is True
    windows = list(read_tensors(runs["sync"] / "recording.mcap",
                                paths.tensor_topic("keyframes")))
    assert windows
    for w in windows:
        depth = w.tensors["depth_m"]
        assert depth.ndim == 3 and depth.shape[1:] == MvsConfig().size
        known = depth[depth > 0]
        # The test room's surfaces lie 0.3-8 m away; most pixels get a depth.
        assert known.size > 0.5 * depth.size and known.min() >= 0.3 - 1e-3
    code, rep, err = _run_cmd(capsys, "replay", runs["sync"] / "recording.mcap", "--report",
                              tmp_path / "replay.json")
    assert code == 0, rep + err
    out = tmp_path / "no_mvs"
    code, _, err = _run(capsys, scene, "--out", out, "--checkpoint", checkpoint, "--no-mvs",
                        "--no-rrd", "--sync", "--threads", "1")
    assert code == 0, err
    assert _summary(out)["mvs"] is False
    plain = next(iter(read_tensors(out / "recording.mcap", paths.tensor_topic("keyframes"))))
    assert "depth_m" not in plain.tensors
    a = next(iter(read_tensors(out / "recording.mcap", paths.tensor_topic("recon")))).tensors
    b = next(iter(read_tensors(runs["sync"] / "recording.mcap",
                               paths.tensor_topic("recon")))).tensors
    assert not np.array_equal(a["depth_m"], b["depth_m"])


def test_no_cue_tta_runs_the_cue_network_once_and_replays_so(scene, tmp_path, capsys):
    import dataclasses

    import torch

    from eprecon.model.checkpoint import save_checkpoint
    from eprecon.model.mono import MonoConfig
    from eprecon.model.network import EPRecon

    # The tiny network with a small cue network whose config asks for augmentation.
    base = tiny_network()
    mono = MonoConfig(image_size=(24, 32), width_mult=0.25, repeats=(1, 1, 1), hidden=8,
                      test_scales=(1.0, 1.5), test_flip=True)
    net = EPRecon(dataclasses.replace(base.config, mono=mono)).eval()
    torch.manual_seed(0)
    net.load_state_dict(base.state_dict(), strict=False)
    ckpt = tmp_path / "tta.safetensors"
    save_checkpoint(ckpt, net, net.config)
    outs = {}
    for name, extra in (("tta", []), ("once", ["--no-cue-tta"])):
        outs[name] = tmp_path / name
        code, _, err = _run(capsys, scene, "--out", outs[name], "--checkpoint", ckpt,
                            "--no-rrd", "--sync", "--threads", "1", *extra)
        assert code == 0, err
    assert _summary(outs["tta"])["cue_tta"] is True
    assert _summary(outs["once"])["cue_tta"] is False
    # The cue network's classes reach the panoptic head: the two runs differ there.
    a, b = (next(iter(read_tensors(outs[n] / "recording.mcap",
                                   paths.tensor_topic("panoptic")))).tensors
            for n in ("tta", "once"))
    assert any(not np.array_equal(a[k], b[k]) for k in a if k in b)
    # The replay re-runs each as it was run (run_config says when the augmentation was off).
    for name in ("tta", "once"):
        code, rep, err = _run_cmd(capsys, "replay", outs[name] / "recording.mcap",
                                  "--checkpoint", ckpt, "--report", tmp_path / f"{name}.json")
        assert code == 0, rep + err


def _run_cmd(capsys, *args: object) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_sensor_depth_needs_depth_images_and_metric_poses(scene, checkpoint, tmp_path, capsys):
    code, _, err = _run(capsys, scene / "video.mp4", "--out", tmp_path / "v", "--intrinsics",
                        scene / "intrinsic" / "intrinsic_color.txt", "--checkpoint",
                        checkpoint, "--sensor-depth")
    _assert_one_line_error(code, err, "video.mp4")
    assert "depth" in err and not (tmp_path / "v").exists()


def test_a_phone_video_turned_by_its_rotation_flag_runs_upright(scene, checkpoint, tmp_path,
                                                                capsys):
    # The scene's video with a 90 deg rotation flag, its poses and its (sensor) intrinsics
    # as given: the run turns the frames, the intrinsics and the cameras together, so the
    # keyframes are those of the unturned input, and the summary says what it did.
    ffmpeg = pytest.importorskip("imageio_ffmpeg").get_ffmpeg_exe()
    import subprocess

    turned = tmp_path / "phone.mp4"
    subprocess.run([ffmpeg, "-hide_banner", "-loglevel", "error", "-display_rotation", "90",
                    "-i", str(scene / "video.mp4"), "-c", "copy", str(turned)], check=True)
    reader = open_sequence(scene, load_depth=False, load_labels=False)
    poses = tmp_path / "poses.txt"
    poses.write_text("".join(" ".join(repr(float(v)) for v in p.reshape(16)) + "\n"
                             for p in reader.poses))
    common = ["--poses", poses, "--intrinsics", scene / "intrinsic" / "intrinsic_color.txt",
              "--checkpoint", checkpoint, "--no-mcap", "--no-rrd", "--threads", "1"]
    code, _, err = _run(capsys, turned, "--out", tmp_path / "turned", *common)
    assert code == 0, err
    code, _, err = _run(capsys, scene / "video.mp4", "--out", tmp_path / "plain", *common)
    assert code == 0, err
    s, plain = _summary(tmp_path / "turned"), _summary(tmp_path / "plain")
    notes = " ".join(s["notes"])
    assert "turned 270 deg clockwise by its rotation flag" in notes
    assert "turned with the frames" in notes
    assert s["keyframes"] == plain["keyframes"] and s["fragments"] == plain["fragments"]


def test_a_read_only_input_folder_is_read_and_left_as_it_was(scene, checkpoint, tmp_path,
                                                             capsys):
    source = tmp_path / "scene"
    shutil.copytree(scene, source)
    before = {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in source.rglob("*")}
    modes = {p: p.stat().st_mode for p in [source, *source.rglob("*")]}
    for p in modes:
        p.chmod(modes[p] & ~0o222)
    try:
        code, _, err = _run(capsys, source, "--out", tmp_path / "out", "--checkpoint",
                            checkpoint, "--no-rrd", "--threads", "1")
    finally:
        for p, mode in modes.items():
            p.chmod(mode)
    assert code == 0, err
    assert {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in source.rglob("*")} == before
    assert _summary(tmp_path / "out")["fragments"] == 2


def test_the_summary_and_terminal_say_where_the_intrinsics_came_from(runs, scene, checkpoint,
                                                                     tmp_path, capsys):
    own = _summary(runs["sync"])["intrinsics"]
    assert own["from"] == "the scannet input's own" and own["width"] == 160
    reader = open_sequence(scene, load_depth=False, load_labels=False)
    poses = tmp_path / "poses.txt"
    poses.write_text("".join(" ".join(repr(float(v)) for v in p.reshape(16)) + "\n"
                             for p in reader.poses))
    code, out, err = _run(capsys, scene / "video.mp4", "--out", tmp_path / "out", "--poses",
                          poses, "--checkpoint", checkpoint, "--no-mcap", "--no-rrd",
                          "--threads", "1", "--keep-intrinsics")
    assert code == 0, err
    guessed = _summary(tmp_path / "out")["intrinsics"]
    assert guessed["from"] == "guessed (60 deg horizontal field of view)"
    assert "intrinsics: guessed (60 deg" in out


def test_on_fragment_reports_each_fused_fragment(scene, checkpoint, tmp_path):
    from pipeline.run import RunConfig, run

    got = []
    result = run(RunConfig(input=scene, out_dir=tmp_path / "out", checkpoint=checkpoint,
                           rrd=False, mcap=False, threads=1, handle_sigint=False,
                           on_fragment=got.append))
    assert [p.fragment for p in got] == list(range(result.summary["fragments"]))
    assert got[-1].keyframes == result.summary["keyframes"]
    import itertools

    assert all(a.elapsed_s <= b.elapsed_s for a, b in itertools.pairwise(got))
    # Each fragment's update came after its window; the summary's figures are ordered.
    lat = result.summary["update_latency_s"]
    assert 0.0 < lat["p50"] <= lat["p90"] <= lat["max"] < result.summary["wall_s"]
    assert all(p.scene_voxels > 0 for p in got)
