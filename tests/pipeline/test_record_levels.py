"""`--record full|review|off`: a review recording holds what a person looks at and the
stages' tensors as hashes (the same hashes a full recording's tensors have); replay, diff
and a run from it refuse it in one line; off writes no recording."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.record import iter_tensors, paths
from pipeline.record.mcap_read import iter_hashes, read_metadata, recorded_topics
from pipeline.record.mcap_sink import McapSink, recording_level
from tests.pipeline.test_model_stages import make_scene, tiny_network


def test_hashes_only_keep_the_full_tensors_hash_and_no_data(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.random((4, 5)).astype(np.float32)
    b = np.arange(6, dtype=">i4").reshape(2, 3)  # big-endian: hashed as stored, little
    sink = McapSink(tmp_path / "r.mcap", level="review")
    sink.log_tensors(paths.hash_topic("recon"), 3, {"a": a, "b": b[:, ::2]},
                     hashes_only=True, timestamp_s=0.5)
    sink.close()
    assert recording_level(read_metadata(tmp_path / "r.mcap")) == "review"
    (kind, index, hashes), = iter_hashes(tmp_path / "r.mcap", paths.hash_topic("recon"))
    assert (kind, index) == ("fragment", 3)
    assert hashes["a"] == hashlib.sha256(a.tobytes()).hexdigest()
    little = np.ascontiguousarray(b[:, ::2]).astype("<i4")
    assert hashes["b"] == hashlib.sha256(little.tobytes()).hexdigest()
    # Readers of exact tensors pass the hash topics by.
    assert list(iter_tensors(tmp_path / "r.mcap")) == []
    with pytest.raises(ValueError, match="level"):
        McapSink(tmp_path / "bad.mcap", level="everything")


def test_a_full_recording_has_no_level_record(tmp_path):
    McapSink(tmp_path / "f.mcap").close()
    assert recording_level(read_metadata(tmp_path / "f.mcap")) == "full"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from eprecon.model.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("levels")
    scene = make_scene(root / "scene")
    net = tiny_network()
    ckpt = save_checkpoint(root / "tiny.safetensors", net, net.config)
    out = {}
    for level in ("full", "review", "off"):
        code = main(["run", str(scene), "--out", str(root / level), "--checkpoint",
                     str(ckpt), "--threads", "1", "--sync", "--record", level])
        assert code == 0
        out[level] = root / level
    out["ckpt"] = ckpt
    out["scene"] = scene
    return out


def test_review_holds_what_a_person_looks_at_and_hashes(runs):
    full, review = runs["full"] / "recording.mcap", runs["review"] / "recording.mcap"
    topics = recorded_topics(review)
    assert not [t for t in topics if t.endswith("/out")]
    for topic in (paths.TOPIC_IMAGE, paths.TOPIC_TF, paths.TOPIC_MESH, paths.TOPIC_BOXES,
                  paths.hash_topic("capture"), paths.hash_topic("recon"),
                  paths.hash_topic("fusion")):
        assert topic in topics, topic
    assert review.stat().st_size < 0.5 * full.stat().st_size
    assert json.loads((runs["review"] / "summary.json").read_text())["record"] == "review"
    assert json.loads((runs["full"] / "summary.json").read_text())["record"] == "full"
    # The same frames: the review's hashes are the full recording's tensors' hashes.
    exact = {r.index: {k: hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest()
                       for k, v in r.tensors.items()}
             for r in iter_tensors(full, paths.tensor_topic("capture"))}
    hashed = {i: h for _, i, h in iter_hashes(review, paths.hash_topic("capture"))}
    assert hashed and hashed == exact


def test_off_writes_no_recording(runs):
    assert not list(runs["off"].glob("recording.*"))
    assert json.loads((runs["off"] / "summary.json").read_text())["record"] == "off"
    assert (runs["off"] / "mesh.ply").exists()


@pytest.mark.parametrize("command", ["replay", "diff", "run"])
def test_a_review_recording_is_refused_where_tensors_are_needed(runs, command, tmp_path,
                                                                capsys):
    review = runs["review"] / "recording.mcap"
    args = {"replay": ["replay", str(review), "--checkpoint", str(runs["ckpt"])],
            "diff": ["diff", str(runs["full"] / "recording.mcap"), str(review)],
            "run": ["run", str(review), "--out", str(tmp_path / "out"),
                    "--checkpoint", str(runs["ckpt"])]}[command]
    code = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and "recording.mcap" in err[0] and "--record full" in err[0], err
    assert not (tmp_path / "out").exists()


def test_an_unknown_level_is_one_line(runs, tmp_path, capsys):
    code = main(["run", str(runs["scene"]), "--out", str(tmp_path / "o"), "--record", "all"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--record must be full, review or off" in err[0]
