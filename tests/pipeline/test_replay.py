"""`eprecon replay` and `eprecon diff`: the golden recording replays bit for bit; a changed
weight of the reconstruction head, or a changed recorded tensor, makes the replay fail and
name the stage and fragment; two runs of one input diff equal (.mcap and .rrd) and a
changed run does not; regenerating the golden reproduces it; bad recordings are one-line
errors (exit 2)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.record import paths
from pipeline.record.mcap_read import recording_is_complete
from pipeline.record.mcap_sink import build_tensor_messages
from pipeline.replay import (
    GOLDEN_CHECKPOINT,
    GOLDEN_RECORDING,
    MeshData,
    ReplayConfig,
    Tolerance,
    chamfer_m,
    compare_arrays,
    content_digest,
    golden_dir,
    label_agreement,
    make_golden,
    replay,
    set_iou,
)
from tests.pipeline.golden_cpu import (
    ATOL_ARGS,
    GOLDEN_ATOL,
    GOLDEN_TOLERANCE,
    RECORDED_CPU,
    SAME_CPU,
)
from tests.pipeline.mcap_edit import rewrite_recording

GOLDEN = golden_dir()
REC = GOLDEN / GOLDEN_RECORDING
CKPT = GOLDEN / GOLDEN_CHECKPOINT
# The reconstruction head value the perturbation test changes: the fine level's TSDF
# output bias (a weight of a hidden unit could sit behind a ReLU that is zero everywhere).
RECON_WEIGHT = "recon.levels.2.tsdf_head.2.bias"


def _cli(capsys, *args: object) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _report(path: Path) -> dict:
    return json.loads(path.read_text())


def changed_checkpoint(src: Path, dst: Path, name: str = RECON_WEIGHT,
                       delta: float = 0.5) -> Path:
    """A copy of `src` with one value of tensor `name` changed by `delta`."""
    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(str(src), framework="np") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
        metadata = f.metadata()
    t = tensors[name].copy()
    t.reshape(-1)[0] += delta
    tensors[name] = t
    save_file(tensors, str(dst), metadata=metadata)
    return dst


def copy_recording(src: Path, dst: Path, topic: str, index: int, tensor: str,
                   edit) -> Path:
    """A copy of an MCAP recording in which one recorded tensor is replaced by
    `edit(array)`, re-encoded with a valid checksum (so only the values are wrong)."""
    import hashlib

    _, tensor_set = build_tensor_messages()
    changed = []

    def message(msg_topic: str, data: bytes) -> bytes:
        if msg_topic != topic:
            return data
        msg = tensor_set()
        msg.ParseFromString(data)
        if msg.index != index:
            return data
        for t in msg.tensors:
            if t.name == tensor:
                a = np.frombuffer(t.data, dtype=np.dtype(t.dtype)).reshape(tuple(t.shape))
                t.data = np.ascontiguousarray(edit(a.copy())).tobytes()
                t.sha256 = hashlib.sha256(t.data).hexdigest()
                changed.append(t.name)
        return msg.SerializeToString()

    rewrite_recording(src, dst, message=message)
    assert changed, (topic, index, tensor)
    return dst


# --------------------------------------------------------------------------- the golden


def test_the_golden_is_small_complete_and_self_describing():
    files = [REC, CKPT, GOLDEN / "summary.json"]
    assert all(f.is_file() for f in files)
    assert sum(f.stat().st_size for f in files) <= 5 * 1024 * 1024
    assert recording_is_complete(REC)
    summary = json.loads((GOLDEN / "summary.json").read_text())
    assert summary["checkpoint"] == GOLDEN_CHECKPOINT and summary["threads"] == 1
    assert summary["fragments"] == 3 and summary["model"] == "tiny"
    assert summary["mesh"]["faces"] > 0 and summary["instances"] > 0


def test_replaying_the_golden_passes_bit_for_bit(tmp_path, capsys):
    report_path = tmp_path / "replay.json"
    code, out, err = _cli(capsys, "replay", REC, "--report", report_path, *ATOL_ARGS)
    assert code == 0, out + err
    r = _report(report_path)
    assert r["passed"] and r["first_failure"] is None
    # Defaults come from the golden's summary.json: its checkpoint and thread count.
    assert Path(r["settings"]["checkpoint"]).resolve() == CKPT.resolve()
    assert r["settings"]["threads"] == 1 and r["settings"]["atol"] == GOLDEN_ATOL
    # On a CPU of other vector instructions the replay says so.
    assert any("recorded on" in n for n in r["notes"]) == (
        RECORDED_CPU is not None and not SAME_CPU)
    rows = {(row["stage"], row["where"]) for row in r["rows"]}
    assert ("pose", "frames") in rows and ("fusion", "final") in rows
    for stage in ("keyframes", "depth_prior", "recon", "panoptic", "fusion"):
        assert {(stage, str(f)) for f in range(3)} <= rows, stage
    for row in r["rows"]:
        assert row["ok"] and row["max_abs"] <= GOLDEN_ATOL, row["stage"]
        assert row["voxel_iou"] in (None, 1.0) and row["label_agreement"] in (None, 1.0)
    assert all(row["chamfer_m"] <= GOLDEN_ATOL for row in r["rows"]
               if row["stage"] == "fusion")
    # The table: a header and one line per row, then the verdict.
    lines = out.splitlines()
    assert lines[0].split()[:4] == ["stage", "fragment", "tensors", "differ"]
    assert any(line.startswith("recon ") and line.rstrip().endswith("ok") for line in lines)
    assert "replay: all 17 rows within tolerance" in out


def test_a_changed_reconstruction_weight_fails_and_names_recon(tmp_path, capsys):
    ckpt = changed_checkpoint(CKPT, tmp_path / "changed.safetensors")
    report_path = tmp_path / "replay.json"
    code, out, _ = _cli(capsys, "replay", REC, "--checkpoint", ckpt, "--report", report_path,
                        *ATOL_ARGS)
    assert code == 1
    assert "first: stage 'recon' fragment 0: tensor 'levels/2/tsdf'" in out
    r = _report(report_path)
    assert r["first_failure"]["stage"] == "recon" and r["first_failure"]["fragment"] == 0
    by_stage: dict[str, list[bool]] = {}
    for row in r["rows"]:
        by_stage.setdefault(row["stage"], []).append(row["ok"])
    # Only the reconstruction reads that weight; the stages after it re-run on the
    # recorded reconstruction, so they still pass: the failure points at the change.
    assert not any(by_stage["recon"])
    assert all(all(by_stage[s]) for s in ("pose", "keyframes", "depth_prior", "panoptic",
                                          "fusion"))
    recon0 = next(row for row in r["rows"] if row["stage"] == "recon")
    bad = {t["name"] for t in recon0["tensors"] if not t["ok"]}
    assert bad == {"levels/2/tsdf"}
    assert 0 < recon0["max_abs"] < math.inf and recon0["voxel_iou"] == 1.0
    # A tolerance larger than the change lets it through.
    code, _, _ = _cli(capsys, "replay", REC, "--checkpoint", ckpt, "--stages", "recon",
                      "--atol", "10", "--report", report_path)
    assert code == 0


def test_a_changed_recorded_tensor_fails_and_names_its_stage(tmp_path, capsys):
    def bump(a: np.ndarray) -> np.ndarray:
        a.reshape(-1)[0] += np.float32(0.25)
        return a

    rec = copy_recording(REC, tmp_path / "recording.mcap", paths.tensor_topic("panoptic"),
                         1, "fine/tsdf", bump)
    report_path = tmp_path / "replay.json"
    code, out, _ = _cli(capsys, "replay", rec, "--checkpoint", CKPT, "--threads", "1",
                        "--report", report_path, *ATOL_ARGS)
    assert code == 1
    assert "first: stage 'panoptic' fragment 1: tensor 'fine/tsdf'" in out
    r = _report(report_path)
    failed = [(row["stage"], row["where"]) for row in r["rows"] if not row["ok"]]
    # Fusion re-runs on the changed recorded value, so its outputs no longer match either.
    assert failed[0] == ("panoptic", "1") and all(s in ("panoptic", "fusion")
                                                  for s, _ in failed)
    row = next(x for x in r["rows"] if (x["stage"], x["where"]) == ("panoptic", "1"))
    assert row["max_abs"] == pytest.approx(0.25, rel=1e-3)


def test_replay_in_python_selects_stages_and_reports_timings():
    report = replay(ReplayConfig(REC, stages=("depth_prior", "recon"),
                                 tolerance=GOLDEN_TOLERANCE))
    assert report.passed
    assert {r.stage for r in report.rows} == {"depth_prior", "recon"}
    assert all(r.ms is not None and r.ms > 0 for r in report.rows)
    assert report.settings["stages"] == ["depth_prior", "recon"]


def test_a_killed_runs_recording_replays_what_it_holds(tmp_path, capsys):
    cut = tmp_path / "recording.mcap"
    data = REC.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    assert not recording_is_complete(cut)
    report_path = tmp_path / "replay.json"
    code, out, err = _cli(capsys, "replay", cut, "--checkpoint", CKPT, "--report",
                          report_path, *ATOL_ARGS)
    assert code == 0, out + err
    r = _report(report_path)
    assert any("incomplete" in n for n in r["notes"])
    assert 0 < sum(1 for row in r["rows"] if row["stage"] == "recon") < 3


# --------------------------------------------------------------------------- bad input


def _not_ours(tmp_path: Path) -> Path:
    """A valid MCAP file with a Foxglove topic only."""
    from pipeline.record.mcap_sink import McapSink

    sink = McapSink(tmp_path / "foreign.mcap")
    sink.log_fbv(0, _grid())
    sink.close()
    return tmp_path / "foreign.mcap"


def _grid():
    from eprecon.geometry.volume import VoxelGrid

    return VoxelGrid((0.0, 0.0, 0.0), 0.04, (4, 4, 4))


def _corrupt(tmp_path: Path) -> Path:
    """The golden with a run of bytes inside one of its chunks overwritten (the middle of
    the first chunk record past a third of the file: a fixed offset can land in a
    message index, which no reader of ours depends on)."""
    import struct

    data = bytearray(REC.read_bytes())
    pos, mid = 8, None  # records after the 8-byte magic: opcode, u64 length, content
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x06 and pos >= len(data) // 3:  # a Chunk
            mid = pos + 9 + length // 2
            break
        pos += 9 + length
    assert mid is not None, "the golden has no chunk past a third of its bytes"
    data[mid:mid + 64] = b"\x00" * 64
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("case", ["missing", "not mcap", "not ours", "corrupt",
                                  "foreign checkpoint", "bad stage", "bad atol"])
def test_bad_input_is_a_one_line_error(case, tmp_path, capsys):
    rec, extra, needle = REC, [], None
    if case == "missing":
        rec, needle = tmp_path / "nope.mcap", "nope.mcap"
    elif case == "not mcap":
        rec = tmp_path / "notes.mcap"
        rec.write_text("not a recording\n" * 20)
        needle = "not an MCAP file"
    elif case == "not ours":
        rec, needle = _not_ours(tmp_path), "not an eprecon recording"
    elif case == "corrupt":
        rec, needle = _corrupt(tmp_path), "corrupt.mcap"
    elif case == "foreign checkpoint":
        ckpt = tmp_path / "weights.safetensors"
        ckpt.write_bytes(b"\x00" * 64)
        extra, needle = ["--checkpoint", ckpt], "weights.safetensors"
    elif case == "bad stage":
        extra, needle = ["--stages", "recon,bogus"], "bogus"
    else:
        extra, needle = ["--atol", "-1"], "--atol"
    code, out, err = _cli(capsys, "replay", rec, "--report", tmp_path / "r.json", *extra)
    assert code == 2, out + err
    assert err.count("\n") == 1 and err.startswith("eprecon replay: error: "), err
    assert needle in err and "Traceback" not in err


def test_diff_needs_two_recordings_of_one_kind(tmp_path, capsys):
    code, _, err = _cli(capsys, "diff", REC, tmp_path / "x.rrd")
    assert code == 2 and err.count("\n") == 1
    code, _, err = _cli(capsys, "diff", REC, tmp_path / "missing.mcap")
    assert code == 2 and "missing.mcap" in err and err.count("\n") == 1


# --------------------------------------------------------------------------- determinism


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """The golden recording run again as input: twice as it is (threaded, the stages
    overlapping), once with a changed reconstruction weight, once under bfloat16."""
    root = tmp_path_factory.mktemp("runs")
    changed = changed_checkpoint(CKPT, root / "changed.safetensors")
    out = {}
    for name, ckpt, extra in (("a", CKPT, []), ("b", CKPT, []), ("changed", changed, []),
                              ("bf16", CKPT, ["--bf16", "--no-rrd"])):
        folder = root / name
        assert main(["run", str(REC), "--out", str(folder), "--checkpoint", str(ckpt),
                     "--threads", "1", "--record", "full", *extra]) == 0
        out[name] = folder
    return out


def test_two_runs_of_one_input_are_bit_identical(runs, tmp_path, capsys):
    a, b = runs["a"], runs["b"]
    code, out, _ = _cli(capsys, "diff", a / "recording.mcap", b / "recording.mcap",
                        "--report", tmp_path / "diff.json")
    assert code == 0, out
    r = _report(tmp_path / "diff.json")
    stages = {row["stage"] for row in r["rows"]}
    assert {"capture", "pose", "keyframes", "depth_prior", "recon", "panoptic",
            "fusion"} <= stages
    assert "topic /camera/image" in stages and "topic /scene/mesh" in stages
    code, out, _ = _cli(capsys, "diff", a / "recording.rrd", b / "recording.rrd")
    assert code == 0, out
    assert "equal" in out
    # The whole pipeline run on the golden's input reproduces the golden itself.
    code, out, _ = _cli(capsys, "diff", REC, a / "recording.mcap", *ATOL_ARGS,
                        "--report", tmp_path / "golden.json")
    if SAME_CPU:
        assert code == 0, out
    else:  # the tensors within tolerance; the Foxglove messages' floats are compared as bytes
        rows = _report(tmp_path / "golden.json")["rows"]
        assert all(row["ok"] for row in rows if not row["stage"].startswith("topic ")), out


def test_a_changed_run_diffs_different(runs, capsys):
    a, c = runs["a"], runs["changed"]
    code, out, _ = _cli(capsys, "diff", a / "recording.mcap", c / "recording.mcap")
    assert code == 1
    assert "first: stage 'recon' fragment 0" in out
    code, out, _ = _cli(capsys, "diff", a / "recording.rrd", c / "recording.rrd")
    assert code == 1 and "equal" not in out.splitlines()[0]


def test_a_bfloat16_run_replays_bit_for_bit(runs, capsys):
    # The run's own summary.json gives the checkpoint and threads; bfloat16 autocast is
    # told by the recorded tensors (stored as their bits under `<name>.bf16`).
    rec = runs["bf16"] / "recording.mcap"
    code, out, _ = _cli(capsys, "replay", rec)
    assert code == 0, out
    r = _report(runs["bf16"] / "replay.json")
    assert r["settings"]["bf16"] is True and r["passed"]
    dp = next(row for row in r["rows"] if row["stage"] == "depth_prior")
    assert any(t["name"].endswith(".bf16") for t in dp["tensors"])


def test_regenerating_the_golden_reproduces_it(tmp_path, capsys):
    made = make_golden(tmp_path / "golden")
    for name in (GOLDEN_RECORDING, GOLDEN_CHECKPOINT):
        _, size, before, after = made.files[name]
        assert before is None and size > 0
        # The recording bit for bit on the CPU kind that made it (elsewhere even the
        # generated room's pixels differ); the checkpoint everywhere.
        if SAME_CPU or name == GOLDEN_CHECKPOINT:
            assert after == content_digest(GOLDEN / name), name
    code, out, _ = _cli(capsys, "replay", tmp_path / "golden" / GOLDEN_RECORDING)
    assert code == 0, out   # and the new golden replays on the machine that made it
    code, out, _ = _cli(capsys, "replay", "--regenerate-golden", tmp_path / "golden")
    assert code == 0
    assert out.count("(unchanged)") == 2 and "summary.json" in out


# --------------------------------------------------------------------------- helpers


def test_comparison_rules():
    tol = Tolerance()
    a = np.array([1.0, np.nan, np.inf], dtype=np.float32)
    assert compare_arrays("x", a, a.copy(), tol).ok  # NaN and inf where the other has them
    b = a.copy()
    b[0] = 1.5
    d = compare_arrays("x", a, b, tol)
    assert not d.ok and d.max_abs == 0.5 and d.max_rel == pytest.approx(0.5)
    assert compare_arrays("x", a, b, Tolerance(atol=0.5)).ok
    assert compare_arrays("x", a, b, Tolerance(rtol=0.5)).ok
    assert not compare_arrays("x", a, b.astype(np.float64), Tolerance(atol=1)).ok
    ints = np.array([1, 2, 3])
    assert not compare_arrays("i", ints, ints + np.array([0, 0, 1]), Tolerance(atol=10)).ok
    assert not compare_arrays("x", a, None, tol).ok
    c = np.array([[0, 0, 0], [1, 2, 3], [4, 5, 6]])
    assert set_iou(c, c[::-1]) == 1.0
    assert set_iou(c, c[:2]) == pytest.approx(2 / 3)
    la = {"p/coords": c, "p/semantic": np.array([1, 2, 3]), "p/instance": np.array([0, 1, 1])}
    lb = {"p/coords": c[::-1], "p/semantic": np.array([3, 2, 9]),
          "p/instance": np.array([1, 1, 0])}
    assert label_agreement(la, lb) == pytest.approx(2 / 3)  # the voxel at (0,0,0): 1 vs 9
    m = MeshData(np.array([[0.0, 0, 0], [1, 0, 0]]), np.zeros((0, 3), np.int64))
    shifted = MeshData(m.vertices + np.array([0, 0.1, 0]), m.faces)
    assert chamfer_m(m, m) == 0 and chamfer_m(m, shifted) == pytest.approx(0.1)


def test_golden_dir_is_in_the_checkout():
    assert GOLDEN == Path(__file__).resolve().parents[2] / "recordings" / "golden"
