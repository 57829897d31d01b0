"""`eprecon profile` and `eprecon run --torch-profile`: per-stage latencies per fragment
from the run's Rerun Scalars (`perf/`), agreeing with its summary; a recording alone is
profiled by replaying it; the plot and the JSON are written; a Chrome trace of one
fragment."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.record import paths
from pipeline.replay import GOLDEN_CHECKPOINT, GOLDEN_RECORDING, golden_dir
from tests.pipeline.golden_cpu import SAME_CPU

GOLDEN = golden_dir()
REC = GOLDEN / GOLDEN_RECORDING
CKPT = GOLDEN / GOLDEN_CHECKPOINT
FRAME_STAGES = ("capture", "pose", "keyframes")
FRAGMENT_STAGES = ("depth_prior", "recon", "panoptic", "fusion")


def _cli(capsys, *args: object) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """The golden's input run threaded (the stages overlapping, so there are queue waits),
    with both recordings."""
    out = tmp_path_factory.mktemp("run")
    assert main(["run", str(REC), "--out", str(out), "--checkpoint", str(CKPT),
                 "--threads", "1"]) == 0
    return out


def test_profile_of_a_run_reads_its_recorded_timings(run_dir, tmp_path, capsys):
    code, out, err = _cli(capsys, "profile", run_dir, "--out", tmp_path)
    assert code == 0, err
    p = json.loads((tmp_path / "profile.json").read_text())
    s = json.loads((run_dir / "summary.json").read_text())
    assert p["source"].endswith("recording.rrd")
    assert p["fragments"] == s["fragments"] == 3 and p["keyframes"] == s["keyframes"]
    assert p["keyframes_per_s"] == s["keyframes_per_s"]
    assert p["peak_rss_mb"] == s["peak_rss_mb"]
    assert list(p["stages"]) == [*FRAME_STAGES, *FRAGMENT_STAGES]
    for name, st in p["stages"].items():
        want = s["stages"][name]
        # The Scalars the run logged are the samples its summary was computed from.
        assert st["calls"] == want["calls"], name
        for key in ("p50_ms", "p95_ms", "max_ms"):
            assert st[key] == pytest.approx(want[key], abs=2e-3), (name, key)
        assert len(st["fragment_ms"]) == 3 and len(st["fragment_wait_ms"]) == 3
        # Every call is attributed to exactly one fragment.
        assert sum(st["fragment_ms"]) == pytest.approx(st["total_s"] * 1000, rel=1e-3,
                                                       abs=2.0), name
        assert st["timeline"] == ("frame" if name in FRAME_STAGES else "fragment")
    assert p["stages"]["capture"]["calls"] == 100 and p["stages"]["recon"]["calls"] == 3
    # Threaded: the model stages waited for their inputs at least once.
    assert max(p["stages"][n]["mean_wait_ms"] for n in FRAGMENT_STAGES) > 0
    totals = p["fragment_total_ms"]
    assert len(totals) == 3 and all(t > 0 for t in totals)
    assert totals[0] == pytest.approx(sum(st["fragment_ms"][0] for st in p["stages"].values()),
                                      abs=0.01)
    # The table: one line per stage, then throughput and memory.
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["stage", "timeline", "calls"]
    assert [line.split()[0] for line in lines[1:8]] == [*FRAME_STAGES, *FRAGMENT_STAGES]
    assert "keyframes/s" in lines[8] and "peak memory" in lines[8]
    # The end-of-input work: the stages' finish, the fusion stage's above all.
    assert s["end_of_input_s"] == pytest.approx(sum(v["finish_s"] for v in s["stages"].values()),
                                                abs=0.01)
    assert s["stages"]["fusion"]["finish_s"] > 0 and p["end_of_input_s"] == s["end_of_input_s"]
    share = 100 * s["end_of_input_s"] / s["wall_s"]
    assert lines[9] == f"end of input: {s['end_of_input_s']:.2f} s, {share:.1f} % of the run"
    import cv2

    img = cv2.imread(str(tmp_path / "profile.png"))
    assert img is not None and img.shape == (540, 960, 3)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 8  # bars in several colours


def test_the_timings_are_rerun_scalars_under_perf(run_dir):
    import rerun.chunk as rrc

    seen: dict[str, tuple[str, list[int]]] = {}
    for chunk in rrc.RrdReader(str(run_dir / "recording.rrd")).stream().filter(
            content=f"/{paths.PERF}/**").to_chunks():
        batch = chunk.to_record_batch()
        timeline = "fragment" if "fragment" in batch.schema.names else "frame"
        assert "Scalars:scalars" in batch.schema.names
        entity = str(chunk.entity_path).strip("/")
        old = seen.get(entity, (timeline, []))
        seen[entity] = (timeline, old[1] + batch.column(timeline).to_pylist())
    for stage in FRAGMENT_STAGES:
        for what in ("process_ms", "wait_ms"):
            timeline, index = seen[paths.perf_entity(stage, what)]
            assert timeline == "fragment" and sorted(index) == [0, 1, 2], (stage, what)
    for stage in FRAME_STAGES:
        timeline, index = seen[paths.perf_entity(stage)]
        assert timeline == "frame" and sorted(index) == list(range(100)), stage


def test_profile_writes_beside_its_input_by_default(run_dir, capsys):
    code, out, _ = _cli(capsys, "profile", run_dir / "recording.mcap")
    assert code == 0
    assert (run_dir / "profile.json").is_file() and (run_dir / "profile.png").is_file()
    assert "recording.rrd" in out  # the .rrd beside the .mcap holds the timings


def test_a_recording_alone_is_profiled_by_replaying_it(tmp_path, capsys):
    code, _, err = _cli(capsys, "profile", REC, "--out", tmp_path)
    assert code == 0, err
    p = json.loads((tmp_path / "profile.json").read_text())
    assert p["source"] == "replay" and p["fragments"] == 3 and p["keyframes"] == 23
    assert list(p["stages"]) == ["keyframes", *FRAGMENT_STAGES]
    assert all(len(st["fragment_ms"]) == 3 and st["max_ms"] > 0
               for st in p["stages"].values())
    assert p["keyframes_per_s"] > 0 and p["peak_rss_mb"] > 0
    assert any("measured by replaying" in n for n in p["notes"])
    if SAME_CPU:  # bit for bit where the golden was recorded with these kernels
        assert not any("differs" in n for n in p["notes"])
    assert (tmp_path / "profile.png").is_file()


@pytest.mark.parametrize("case", ["missing", "empty folder", "not a recording"])
def test_profile_bad_input_is_a_one_line_error(case, tmp_path, capsys):
    if case == "missing":
        target = tmp_path / "nope"
    elif case == "empty folder":
        target = tmp_path / "empty"
        target.mkdir()
    else:
        target = tmp_path / "notes.txt"
        target.write_text("hello\n")
    code, _, err = _cli(capsys, "profile", target)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("eprecon profile: error: ")
    assert target.name in err


def test_torch_profile_writes_a_chrome_trace_of_one_fragment(tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, err = _cli(capsys, "run", REC, "--out", out, "--checkpoint", CKPT,
                             "--threads", "1", "--no-rrd", "--sync", "--torch-profile")
    assert code == 0, err
    assert "trace.json" in stdout
    trace = json.loads((out / "trace.json").read_text())
    events = trace["traceEvents"]
    assert isinstance(events, list) and len(events) > 100
    assert all("ph" in e and "name" in e for e in events[:100])
    names = {e["name"] for e in events}
    assert {"depth_prior fragment 1", "recon fragment 1", "panoptic fragment 1"} <= names
    assert trace["eprecon"]["fragment"] == 1
    # The traced re-run happens after the run; the run's outputs are all there.
    assert (out / "summary.json").is_file() and (out / "recording.mcap").is_file()
