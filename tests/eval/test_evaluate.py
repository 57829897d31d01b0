"""The whole protocol and `eprecon eval` on a generated scene: known answers and bad input."""

import json
from dataclasses import replace

import numpy as np
import pytest

from eprecon.data.labels import THING_IDS, nyu40_name
from eprecon.eval.evaluate import (
    SUMMARY_KEYS,
    EvalConfig,
    EvalInputError,
    Prediction,
    evaluate_labels,
    evaluate_prediction,
    find_gt_files,
    load_ground_truth,
    load_prediction,
    pair_folders,
    read_gt_mesh,
)
from eprecon.eval.instance import AP_THRESHOLDS
from eprecon.geometry.ply import write_ply
from pipeline.cli import main

FRAMES = 8


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A small generated scene (320x240, 8 frames) with furniture: bed, chair, door,
    windows, picture."""
    from eprecon.data.synthetic import PRESETS, generate_scene

    cfg = replace(PRESETS["tiny"], width=320, height=240, video=False)
    return generate_scene(tmp_path_factory.mktemp("eval_data"), 0, frames=FRAMES, seed=2,
                          preset=cfg)


@pytest.fixture(scope="module")
def gt(scene):
    return load_ground_truth(scene)


def as_prediction(mesh, path="pred", scores=None):
    """A prediction of a labelled mesh: one entry per instance, its majority label."""
    info = {}
    for i in np.unique(mesh.instances[mesh.instances > 0]):
        label = int(np.bincount(mesh.labels[mesh.instances == i]).argmax())
        info[int(i)] = (label, 0.9 if scores is None else scores.get(int(i), 0.9))
    return Prediction(path, mesh, info)


def write_prediction(folder, pred):
    folder.mkdir(parents=True, exist_ok=True)
    write_ply(folder / "mesh.ply", pred.mesh)
    (folder / "instances.json").write_text(json.dumps(
        [{"id": i, "label": c, "score": s} for i, (c, s) in pred.instances.items()]))
    return folder


def test_ground_truth_reading_and_visibility(gt):
    mesh = gt.mesh
    # Things carry aggregation ids + 1, stuff and ceiling none.
    assert set(np.unique(mesh.labels[mesh.instances > 0])) <= set(THING_IDS)
    assert (mesh.instances[np.isin(mesh.labels, (1, 2, 22))] == 0).all()
    assert len(np.unique(mesh.instances[mesh.instances > 0])) >= 4
    # The cameras see part of the mesh, not all of it (hidden faces, unseen walls).
    assert 0.05 < gt.vertex_seen.mean() < 0.95
    assert 0.05 < gt.points_seen.mean() < 0.95
    assert gt.frames == FRAMES


def test_ground_truth_scored_against_itself(gt):
    ev = evaluate_prediction(as_prediction(gt.mesh), gt)
    row = ev.row
    assert row["fscore"] == 1.0 and row["precision"] == 1.0 and row["recall"] == 1.0
    assert row["acc_cm"] < 1.0 and row["comp_cm"] < 1.0
    assert row["miou"] == 100.0
    assert row["ap50"] == 1.0 and row["ap"] == 1.0 and row["ap25"] == 1.0
    assert row["pq"] == 100.0 and row["pq_things"] == 100.0 and row["pq_stuff"] == 100.0
    assert row["abs_rel"] < 1e-3 and row["delta_1_25"] == 1.0
    assert row["depth_complete"] == pytest.approx(1.0)
    for key in SUMMARY_KEYS:
        assert key in row


def test_mesh_shifted_10cm_fails_at_5cm(gt):
    # Along the diagonal every axis-aligned surface moves 5.8 cm off itself.
    shifted = gt.mesh.replace(vertices=gt.mesh.vertices + np.float32(0.1 / np.sqrt(3)))
    row = evaluate_prediction(as_prediction(shifted), gt).row
    assert row["precision"] < 0.15 and row["recall"] < 0.15
    assert 4.0 < row["acc_cm"] < 10.0


def test_label_swap_lowers_exactly_those_ious(gt):
    base = evaluate_labels(as_prediction(gt.mesh), gt).metrics["iou_per_class"]
    present = [n for n, v in base.items() if not np.isnan(v)]
    # Floor <-> the seen thing class with the most seen vertices.
    seen_labels = gt.mesh.labels[gt.vertex_seen]
    things = [c for c in THING_IDS if nyu40_name(c) in present]
    a, b = 2, max(things, key=lambda c: int((seen_labels == c).sum()))
    assert len(present) >= 4 and nyu40_name(a) in present
    labels = gt.mesh.labels.copy()
    labels[gt.mesh.labels == a] = b
    labels[gt.mesh.labels == b] = a
    swapped = evaluate_labels(as_prediction(gt.mesh.replace(labels=labels)), gt)
    iou = swapped.metrics["iou_per_class"]
    for name in present:
        expected = 0.0 if name in (nyu40_name(a), nyu40_name(b)) else 100.0
        assert iou[name] == expected, name


def test_split_instance_lowers_pq_and_ap_as_defined(gt):
    mesh = gt.mesh
    seen = gt.vertex_seen
    # The thing class with exactly one instance and the most seen vertices.
    counts = {}
    for i in np.unique(mesh.instances[mesh.instances > 0]):
        cls = int(np.bincount(mesh.labels[mesh.instances == i]).argmax())
        counts.setdefault(cls, []).append((int((seen & (mesh.instances == i)).sum()), int(i)))
    single = [(v[0][0], c, v[0][1]) for c, v in counts.items() if len(v) == 1]
    n_seen, cls, iid = max(single)
    assert n_seen >= 200
    # Split it by a plane: about 65 % of its seen vertices on one side.
    members = mesh.instances == iid
    xyz = mesh.vertices[members & seen]
    axis = int(np.argmax(xyz.max(0) - xyz.min(0)))
    cut = np.quantile(xyz[:, axis], 0.65)
    part_b = members & (mesh.vertices[:, axis] > cut)
    new_id = int(mesh.instances.max()) + 1
    instances = mesh.instances.copy()
    instances[part_b] = new_id
    pred = as_prediction(mesh.replace(instances=instances), scores={new_id: 0.5})
    # The seen protocol: only the seen vertices are scored.
    metrics = evaluate_labels(pred, gt, EvalConfig(protocol="seen")).metrics

    iou_a = (members & seen & ~part_b).sum() / n_seen  # the larger part's IoU
    assert 0.55 < iou_a < 0.75 and all(abs(iou_a - t) > 1e-3 for t in AP_THRESHOLDS)
    name = nyu40_name(cls)
    # PQ: the larger part matches (IoU > 0.5), the smaller is a false positive.
    assert metrics["pq_per_class"][name]["pq"] == pytest.approx(100 * iou_a / 1.5)
    assert metrics["pq_per_class"][name]["sq"] == pytest.approx(100 * iou_a)
    others = [v["pq"] for n, v in metrics["pq_per_class"].items()
              if n != name and not np.isnan(v["pq"])]
    assert others and all(v == 100.0 for v in others)
    assert metrics["pq"] == pytest.approx((sum(others) + 100 * iou_a / 1.5)
                                          / (len(others) + 1))
    # AP: the larger part (score 0.9) is a true positive while IoU_a > t; the smaller
    # part scores lower (or has under 100 vertices), so it costs nothing then; above
    # IoU_a nothing is found (AP 0).
    ap = metrics["ap_per_class"][name]
    assert ap["ap50"] == 1.0 and ap["ap25"] == 1.0
    assert ap["ap"] == pytest.approx(np.mean([t < iou_a for t in AP_THRESHOLDS]))
    thing_aps = [v["ap"] for v in metrics["ap_per_class"].values() if not np.isnan(v["ap"])]
    assert metrics["ap"] == pytest.approx(np.mean(thing_aps)) and metrics["ap"] < 1.0


def test_bad_prediction_folders(tmp_path, gt):
    with pytest.raises(EvalInputError, match=r"mesh\.ply: missing"):
        load_prediction(tmp_path)
    good = write_prediction(tmp_path / "good", as_prediction(gt.mesh))
    assert load_prediction(good).instances
    (good / "instances.json").write_text("[{\"id\": 1, \"label\": 5}]")
    with pytest.raises(EvalInputError, match=r"instances\.json: entry 0"):
        load_prediction(good)
    (good / "instances.json").write_text("{not json")
    with pytest.raises(EvalInputError, match=r"instances\.json: not valid JSON"):
        load_prediction(good)
    (good / "instances.json").write_text("[]")
    with pytest.raises(EvalInputError, match="are not listed"):
        load_prediction(good)
    write_ply(good / "mesh.ply", gt.mesh.replace(labels=None))
    with pytest.raises(EvalInputError, match="no 'label' property"):
        load_prediction(good)


def test_ground_truth_files(scene, tmp_path):
    files = find_gt_files(scene)
    assert files.labels_ply.name.endswith("_vh_clean_2.labels.ply")
    with pytest.raises(EvalInputError, match=r"labels\.ply: missing"):
        find_gt_files(tmp_path)
    mesh = read_gt_mesh(files)
    assert mesh.instances is not None and mesh.labels is not None


def test_cli_eval_single_and_several(scene, gt, tmp_path, capsys):
    pred = write_prediction(tmp_path / "scene0000_00", as_prediction(gt.mesh))
    export = tmp_path / "export"
    assert main(["eval", "--pred", str(pred), "--gt", str(scene), "--stride", "4",
                 "--export", str(export)]) == 0
    out = capsys.readouterr().out
    assert "scene0000_00" in out and "mIoU" in out and "wrote" in out
    doc = json.loads((pred / "metrics.json").read_text())
    for key in ("acc_cm", "comp_cm", "precision", "recall", "fscore", "miou", "ap", "ap50",
                "ap25", "pq", "sq", "rq", "pq_things", "pq_stuff"):
        assert key in doc
    assert doc["miou"] == 100.0 and doc["pq"] == 100.0 and doc["ap50"] == 1.0
    assert len(doc["scenes"]) == 1 and doc["config"]["frame_stride"] == 4
    n_vertices = gt.mesh.num_vertices
    assert len((export / "semantic" / "scene0000_00.txt").read_text().split()) == n_vertices
    assert (export / "instance" / "scene0000_00.txt").read_text().count("\n") >= 4

    # Two pairs (the same scene twice, one prediction shifted): rows and the mean.
    shifted = write_prediction(tmp_path / "shifted", as_prediction(
        gt.mesh.replace(vertices=gt.mesh.vertices + np.float32(0.06))))
    target = tmp_path / "both.json"
    assert main(["eval", "--pred", str(pred), str(shifted), "--gt", str(scene), str(scene),
                 "--stride", "4", "--out", str(target)]) == 0
    out = capsys.readouterr().out
    assert "mean (2)" in out
    doc = json.loads(target.read_text())
    assert [r["scene"] for r in doc["scenes"]] == ["scene0000_00", "scene0000_00"]
    assert doc["fscore"] == pytest.approx(np.mean([r["fscore"] for r in doc["scenes"]]))
    assert doc["scenes"][1]["fscore"] < doc["scenes"][0]["fscore"]


def test_folder_pairing(scene, tmp_path):
    preds = tmp_path / "preds"
    (preds / scene.name).mkdir(parents=True)
    (preds / "notes").mkdir()  # no mesh.ply, no matching scene: skipped
    pairs = pair_folders([preds], [scene.parent])
    assert pairs == [(preds / scene.name, scene)]
    (preds / "stray").mkdir()
    (preds / "stray" / "mesh.ply").write_text("")
    with pytest.raises(EvalInputError, match="no ground-truth scene"):
        pair_folders([preds], [scene.parent])
    with pytest.raises(EvalInputError, match="lists 2 folders"):
        pair_folders([preds, preds], [scene])


def test_cli_bad_input_is_one_line_and_writes_nothing(scene, tmp_path, capsys):
    empty = tmp_path / "pred"
    empty.mkdir()
    assert main(["eval", "--pred", str(empty), "--gt", str(scene)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "mesh.ply" in err
    assert list(empty.iterdir()) == []
    # A ground-truth folder without annotations.
    bare = tmp_path / "bare"
    bare.mkdir()
    write_prediction(tmp_path / "p2", as_prediction(read_gt_mesh(find_gt_files(scene))))
    assert main(["eval", "--pred", str(tmp_path / "p2"), "--gt", str(bare)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "labels.ply" in err
    assert not (tmp_path / "p2" / "metrics.json").exists()
    assert main(["eval", "--pred", str(empty), str(empty), "--gt", str(scene)]) == 2
    assert main(["eval", "--gt", str(scene)]) == 2
    assert main(["eval", "--pred", str(empty), "--gt", str(scene), "--stride", "0"]) == 2
    capsys.readouterr()


def test_config_validation():
    with pytest.raises(ValueError):
        EvalConfig(threshold_m=0)
    with pytest.raises(ValueError):
        EvalConfig(frame_stride=0)


def test_save_prediction_round_trip(tmp_path):
    from eprecon.eval.evaluate import load_prediction, save_prediction
    from eprecon.geometry.mesh import Mesh

    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    mesh = Mesh(verts, faces, labels=np.array([5, 5, 5, 1], np.uint16),
                instances=np.array([2, 2, 0, 0], np.int32))
    pred = load_prediction(save_prediction(tmp_path / "p", mesh))
    assert pred.instances == {2: (5, 1.0)}
    np.testing.assert_array_equal(pred.mesh.instances, mesh.instances)
    bare = load_prediction(save_prediction(tmp_path / "q", Mesh(verts, faces)))
    assert bare.instances == {} and (bare.mesh.labels == 0).all()
