"""The two label protocols of `eprecon eval` on a hand-made box room in ScanNet's layout:
`benchmark` scores every ground-truth vertex, `seen` the ones a camera saw, with no 3 m
cap (walls 4-5 m away count)."""

import json

import cv2
import numpy as np
import pytest

from eprecon.eval.evaluate import (
    EvalConfig,
    Prediction,
    evaluate_labels,
    load_ground_truth,
    metrics_document,
    summarize,
)
from eprecon.eval.raycast import MeshRaycaster
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.ply import write_ply

WALL, FLOOR, CHAIR, CEILING = 1, 2, 5, 22
ROOM_M = (6.0, 5.0, 2.6)
EYE = np.array([1.5, 1.5, 1.3])
NAME = "scene0000_00"


def _grid(origin, u, v, step_m=0.25):
    """Vertices and faces of a rectangle origin + a u + b v, a, b in [0, 1]."""
    nu = max(2, round(float(np.linalg.norm(u)) / step_m) + 1)
    nv = max(2, round(float(np.linalg.norm(v)) / step_m) + 1)
    a, b = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
    verts = origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    idx = np.arange(nu * nv).reshape(nu, nv)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return verts, faces


def box_room():
    """The room's mesh: 4 walls, floor, ceiling (one surface each) and a 0.5 m chair
    block; labels, instances and the surface index of every vertex."""
    x, y, z = ROOM_M
    ex, ey, ez = np.eye(3)
    surfaces = [
        (np.zeros(3), x * ex, z * ez, WALL), (np.zeros(3), y * ey, z * ez, WALL),
        (y * ey, x * ex, z * ez, WALL), (x * ex, y * ey, z * ez, WALL),
        (np.zeros(3), x * ex, y * ey, FLOOR), (z * ez, x * ex, y * ey, CEILING),
    ]
    c = np.array([4.0, 3.0, 0.0])
    s = 0.5
    surfaces += [(c, s * ex, s * ez, CHAIR), (c, s * ey, s * ez, CHAIR),
                 (c + s * ey, s * ex, s * ez, CHAIR), (c + s * ex, s * ey, s * ez, CHAIR),
                 (c + s * ez, s * ex, s * ey, CHAIR)]
    verts, faces, labels, surface = [], [], [], []
    base = 0
    for k, (o, u, v, label) in enumerate(surfaces):
        vv, ff = _grid(o, u, v, 0.05 if label == CHAIR else 0.25)
        verts.append(vv)
        faces.append(ff + base)
        labels.append(np.full(len(vv), label))
        surface.append(np.full(len(vv), k))
        base += len(vv)
    labels = np.concatenate(labels)
    surface = np.concatenate(surface)
    instances = np.where(labels == CHAIR, 1, 0)
    mesh = Mesh(np.concatenate(verts).astype(np.float32), np.concatenate(faces),
                labels=labels.astype(np.uint16), instances=instances.astype(np.int32))
    return mesh, surface


def _look(yaw, pitch):
    """world_from_cam at EYE (OpenCV axes: +z forward, +y down), z-up world."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, fwd], 1)
    pose[:3, 3] = EYE
    return pose


def write_box_room(root):
    """The room in ScanNet's layout, filmed from EYE turning round at three pitches."""
    scene = root / NAME
    for sub in ("color", "depth", "pose", "intrinsic"):
        (scene / sub).mkdir(parents=True)
    mesh, surface = box_room()
    write_ply(scene / f"{NAME}_vh_clean_2.labels.ply", mesh.replace(instances=None))
    (scene / f"{NAME}_vh_clean_2.0.010000.segs.json").write_text(
        json.dumps({"sceneId": NAME, "segIndices": surface.tolist()}))
    # Walls, floor and ceiling are objects of their own, as in ScanNet; the chair's five
    # faces are one object.
    names = {WALL: "wall", FLOOR: "floor", CEILING: "ceiling", CHAIR: "chair"}
    groups = [{"id": k, "objectId": k, "segments": [k], "label": names[lab]}
              for k, lab in enumerate([WALL] * 4 + [FLOOR, CEILING])]
    groups.append({"id": 6, "objectId": 6, "segments": list(range(6, 11)), "label": "chair"})
    (scene / f"{NAME}.aggregation.json").write_text(json.dumps(
        {"sceneId": NAME, "segGroups": groups,
         "segmentsFile": f"{NAME}_vh_clean_2.0.010000.segs.json"}))
    k = np.array([[80.0, 0, 79.5], [0, 80.0, 59.5], [0, 0, 1]])
    k4 = np.eye(4)
    k4[:3, :3] = k
    for f in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        np.savetxt(scene / "intrinsic" / f, k4)
    caster = MeshRaycaster(mesh)
    i = 0
    for pitch in np.radians([-40.0, 0.0, 40.0]):
        for yaw in np.radians(np.arange(0, 360, 30)):
            pose = _look(yaw, pitch)
            depth = caster.render_depth(k, pose, 120, 160)
            cv2.imwrite(str(scene / "depth" / f"{i}.png"),
                        np.round(depth * 1000).astype(np.uint16))
            cv2.imwrite(str(scene / "color" / f"{i}.jpg"), np.zeros((120, 160, 3), np.uint8))
            np.savetxt(scene / "pose" / f"{i}.txt", pose)
            i += 1
    return scene


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return write_box_room(tmp_path_factory.mktemp("box_room"))


@pytest.fixture(scope="module")
def room_gt(room):
    return load_ground_truth(room, EvalConfig(protocol="seen"))


def test_seen_counts_every_wall_the_walk_sees(room, room_gt):
    mesh = room_gt.mesh
    wall = mesh.labels == WALL
    far = np.linalg.norm(mesh.vertices - EYE, axis=1) > 3.5
    assert (wall & far).sum() > 0.3 * wall.sum()  # a third of the walls lie beyond 3.5 m
    # The camera turns round at three pitches: every wall vertex is seen.
    assert room_gt.vertex_seen[wall].mean() > 0.99
    # The chair block is seen only on the faces that turn towards the camera.
    chair = mesh.labels == CHAIR
    assert 0.2 < room_gt.vertex_seen[chair].mean() < 0.9
    # A 3 m range (the geometry protocol's) would drop the far walls: the rule matters.
    capped = load_ground_truth(room, EvalConfig(protocol="seen", seen_max_depth_m=3.0))
    lost = wall & room_gt.vertex_seen & ~capped.vertex_seen
    assert lost.sum() > 0.2 * wall.sum()
    assert (np.linalg.norm(mesh.vertices[lost] - EYE, axis=1) > 3.0).all()


def _as_prediction(mesh):
    """The mesh as a prediction: its one instance (the chair's) with confidence 0.9."""
    ids = np.unique(mesh.instances[mesh.instances > 0])
    return Prediction("pred", mesh, {int(i): (CHAIR, 0.9) for i in ids})


def test_unseen_vertices_count_only_under_the_benchmark_protocol(room_gt):
    mesh = room_gt.mesh
    unseen_chair = (mesh.labels == CHAIR) & ~room_gt.vertex_seen
    assert unseen_chair.sum() >= 100
    # The prediction calls the chair's unseen faces floor and leaves them out of the
    # chair's instance.
    labels = mesh.labels.copy()
    labels[unseen_chair] = FLOOR
    inst = mesh.instances.copy()
    inst[unseen_chair] = 0
    pred = _as_prediction(mesh.replace(labels=labels, instances=inst))

    seen = evaluate_labels(pred, room_gt, EvalConfig(protocol="seen"))
    assert seen.metrics["miou"] == 100.0 and seen.metrics["ap"] == 1.0
    assert seen.scored.sum() == room_gt.vertex_seen.sum()

    bench = evaluate_labels(pred, room_gt, EvalConfig(protocol="benchmark"))
    assert bench.scored.all()
    n_chair = int((mesh.labels == CHAIR).sum())
    n_floor = int((mesh.labels == FLOOR).sum())
    n_miss = int(unseen_chair.sum())
    iou = bench.metrics["iou_per_class"]
    assert iou["chair"] == pytest.approx(100 * (n_chair - n_miss) / n_chair)
    assert iou["floor"] == pytest.approx(100 * n_floor / (n_floor + n_miss))
    assert iou["wall"] == 100.0
    # The chair's instance: IoU (n_chair - n_miss) / n_chair, matched below that value.
    chair_iou = (n_chair - n_miss) / n_chair
    assert bench.metrics["ap50"] == float(chair_iou > 0.5)


def test_metrics_document_names_its_protocol(room, room_gt):
    from eprecon.eval.evaluate import evaluate_prediction

    config = EvalConfig(protocol="seen", frame_stride=6)
    ev = evaluate_prediction(_as_prediction(room_gt.mesh), room_gt, config)
    doc = metrics_document([ev], summarize([ev]), config)
    assert doc["protocol"] == "seen" and doc["scenes"][0]["protocol"] == "seen"
    assert "seen" in doc["protocol_description"]
    assert doc["config"]["protocol"] == "seen"
    with pytest.raises(ValueError, match="protocol"):
        EvalConfig(protocol="everything")


def test_cli_protocol_and_ground_truth_export(room, room_gt, tmp_path, capsys):
    from eprecon.eval.evaluate import save_prediction
    from pipeline.cli import main

    pred = save_prediction(tmp_path / NAME, room_gt.mesh,
                           _as_prediction(room_gt.mesh).instances)
    export = tmp_path / "export"
    assert main(["eval", "--pred", str(pred), "--gt", str(room), "--stride", "6",
                 "--protocol", "seen", "--export", str(export)]) == 0
    out = capsys.readouterr().out
    assert "protocol: seen" in out
    assert json.loads((pred / "metrics.json").read_text())["protocol"] == "seen"
    gt_sem = np.loadtxt(export / "gt_semantic" / f"{NAME}.txt", dtype=np.int64)
    gt_ins = np.loadtxt(export / "gt_instance" / f"{NAME}.txt", dtype=np.int64)
    np.testing.assert_array_equal(gt_sem, room_gt.mesh.labels)
    np.testing.assert_array_equal(gt_ins, room_gt.mesh.labels * 1000 + room_gt.mesh.instances)
    assert main(["eval", "--pred", str(pred), "--gt", str(room), "--protocol", "all"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--protocol" in err
