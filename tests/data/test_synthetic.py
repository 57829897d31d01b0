"""The synthetic scene generator: determinism, layout, geometry, labels, cameras, CLI."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from plyfile import PlyData

from eprecon.data.labels import CEILING_ID, SCANNET20_IDS
from eprecon.data.synthetic import (
    PRESETS,
    build_scene_description,
    generate_dataset,
    generate_scene,
    load_scene,
    scene_intrinsics,
    scene_labels_at,
    scene_mesh,
    scene_sdf,
)
from eprecon.data.synthetic.layout import (
    WALL_EMBEDDED,
    build_scene,
    parts_inside_room,
    parts_overlap,
)
from eprecon.data.synthetic.render import RenderConfig, Renderer
from eprecon.data.synthetic.scene import Part, Room, Scene, points_in_polygon, surface_table
from eprecon.data.synthetic.trajectory import camera_pose, keyframes
from eprecon.geometry.camera import Intrinsics

# Small images keep the rendering tests fast; the layout and geometry are unchanged.
SMALL = replace(PRESETS["tiny"], width=160, height=120, video=True)
BRIEF_THINGS = {3, 4, 5, 6, 7, 10, 11, 12, 14, 16, 24, 33, 34, 36, 39}


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    return generate_scene(out, 3, frames=4, seed=11, preset=SMALL)


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _layouts(n, start=0):
    cfg = PRESETS["default"].layout
    for s in range(start, start + n):
        yield build_scene(np.random.default_rng(np.random.SeedSequence(s, spawn_key=(s,))), cfg)


def test_same_seed_same_bytes_with_workers(tmp_path, small_scene):
    again = generate_scene(tmp_path / "a", 3, frames=4, seed=11, preset=SMALL)
    assert _files(again) == _files(small_scene)
    # Two workers produce exactly what one does, scene by scene.
    paths = generate_dataset(tmp_path / "b", 2, frames=2, seed=5, preset=SMALL, workers=2,
                             progress=False)
    for i, p in enumerate(paths):
        one = generate_scene(tmp_path / "c", i, frames=2, seed=5, preset=SMALL)
        assert _files(p) == _files(one)
    other = generate_scene(tmp_path / "d", 3, frames=4, seed=12, preset=SMALL)
    assert _files(other) != _files(small_scene)


def test_scannet_layout(small_scene):
    root = small_scene
    name = root.name
    assert name == "scene0003_00" and not list(root.parent.glob("*.tmp"))
    for sub, ext in (("color", "jpg"), ("depth", "png"), ("pose", "txt"), ("label", "png"),
                     ("instance", "png")):
        assert sorted(p.name for p in (root / sub).iterdir()) == sorted(
            f"{i}.{ext}" for i in range(4))
    k = np.loadtxt(root / "intrinsic" / "intrinsic_color.txt")
    assert k.shape == (4, 4) and abs(k[0, 0] - 577.87 * 160 / 640) < 5
    assert np.array_equal(k, np.loadtxt(root / "intrinsic" / "intrinsic_depth.txt"))
    pose = np.loadtxt(root / "pose" / "0.txt")
    assert pose.shape == (4, 4) and np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3),
                                                atol=1e-6)
    assert cv2.imread(str(root / "color" / "0.jpg")).shape == (120, 160, 3)
    depth = cv2.imread(str(root / "depth" / "0.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (120, 160) and depth.max() > 0
    ply = PlyData.read(str(root / f"{name}_vh_clean_2.ply"))
    names = [p.name for p in ply["vertex"].properties]
    assert names == ["x", "y", "z", "red", "green", "blue", "alpha"]
    labels = PlyData.read(str(root / f"{name}_vh_clean_2.labels.ply"))["vertex"]["label"]
    assert len(labels) == ply["vertex"].count
    allowed = set(SCANNET20_IDS) | {CEILING_ID}
    assert set(np.unique(labels).tolist()) <= allowed
    for sub in ("label",):
        for p in (root / sub).iterdir():
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint16 and set(np.unique(img).tolist()) <= allowed | {0}
    segs = json.loads((root / f"{name}_vh_clean_2.0.010000.segs.json").read_text())
    assert len(segs["segIndices"]) == ply["vertex"].count
    agg = json.loads((root / f"{name}.aggregation.json").read_text())
    seg_ids = set(segs["segIndices"])
    covered = [s for g in agg["segGroups"] for s in g["segments"]]
    assert sorted(covered) == sorted(seg_ids)  # every segment in exactly one group
    desc = json.loads((root / "scene.json").read_text())
    n_things = len(desc["objects"])
    assert {g["objectId"] for g in agg["segGroups"]} >= set(range(n_things))
    assert {"wall", "floor", "ceiling"} <= {g["label"] for g in agg["segGroups"]}
    cap = cv2.VideoCapture(str(root / "video.mp4"))
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 4


def test_mesh_edges_are_short():
    scene, _ = build_scene_description(0, 0, SMALL, 2)
    mesh = scene_mesh(scene, 0.1)
    tri = mesh.vertices[mesh.faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    # Subdivided quads: sides <= 10 cm, so diagonals <= 10 cm * sqrt(2).
    assert edges.max() <= 0.1 * math.sqrt(2) + 1e-9


def test_objects_do_not_intersect_and_stay_in_room():
    for scene in _layouts(25):
        by_obj = {}
        for p in scene.parts:
            by_obj.setdefault(p.instance, []).append(p)
        ids = sorted(by_obj)
        assert ids == list(range(1, len(scene.objects) + 1))
        assert 5 <= len(ids) <= 25
        for a in range(len(ids)):
            parts = by_obj[ids[a]]
            if parts[0].label not in WALL_EMBEDDED:
                assert parts_inside_room(parts, scene.room)
            for b in range(a + 1, len(ids)):
                assert not parts_overlap(parts, by_obj[ids[b]]), (ids[a], ids[b])


def test_many_thing_classes_appear():
    seen = set()
    for scene in _layouts(12, start=100):
        seen |= {o.label for o in scene.objects}
    assert len(seen & BRIEF_THINGS) >= 12, sorted(seen)
    assert {8, 9} <= seen


def _box_room(w=6.0, d=4.0, h=3.0):
    return Scene(Room(np.array([[0, 0], [w, 0], [w, d], [0, d]], float), h), (), ())


def test_sdf_is_exact_for_room_and_parts():
    box = Part("box", (3.0, 2.0, 0.5), (1.0, 0.5, 1.0), 0.3, 7, 1, 0, 0)
    cyl = Part("cylinder", (1.0, 1.0, 0.25), (0.4, 0.4, 0.5), 0.0, 39, 2, 1, 0)
    scene = replace(_box_room(), parts=(box, cyl))
    pts = np.array([[0.5, 3.0, 2.0], [5.0, 3.5, 2.9], [1.0, 1.0, 1.0], [1.5, 1.0, 0.4],
                    [3.0, 2.0, 1.5], [-1.0, 2.0, 1.5]])
    sdf = scene_sdf(scene, pts)
    assert np.allclose(sdf, [0.5, 0.1, 0.5, 0.3, 0.5, -1.0])
    sem, inst = scene_labels_at(scene, pts)
    assert sem.tolist() == [1, 22, 39, 39, 7, 1] and inst.tolist() == [0, 0, 2, 2, 1, 0]


def test_depth_is_z_depth():
    scene = _box_room(20.0, 20.0, 3.0)
    k = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    r = Renderer(scene, scene_mesh(scene), surface_table(scene), RenderConfig(shadows=False))
    # Camera at y = 18, facing +y: the wall y = 20 is 2 m ahead, level with the camera.
    pose = camera_pose(np.array([10.0, 18.0, 1.5]), math.pi / 2, 0.0, 0.0)
    view, _ = r.render(pose, k, np.random.default_rng(0))
    on_wall = view.surface == 2  # edge 2 runs along y = 20
    assert on_wall.mean() > 0.5
    assert np.allclose(view.depth_m[on_wall], 2.0, atol=1e-5)


def _backproject(root, i):
    k = np.loadtxt(root / "intrinsic" / "intrinsic_depth.txt")
    pose = np.loadtxt(root / "pose" / f"{i}.txt")
    d = cv2.imread(str(root / "depth" / f"{i}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
    v, u = np.nonzero(d > 0)
    z = d[v, u]
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], 1)
    return cam @ pose[:3, :3].T + pose[:3, 3], v, u


def test_depth_agrees_with_sdf_and_labels_with_scene(small_scene):
    scene = load_scene(small_scene)
    by_inst = {o.instance: o.label for o in scene.objects}
    for i in (0, 3):
        pts, v, u = _backproject(small_scene, i)
        # mm quantisation of the depth PNG: < 0.5 mm along z, < 1 mm in 3D.
        assert np.abs(scene_sdf(scene, pts)).max() < 1e-3
        sem = cv2.imread(str(small_scene / "label" / f"{i}.png"), cv2.IMREAD_UNCHANGED)[v, u]
        inst = cv2.imread(str(small_scene / "instance" / f"{i}.png"),
                          cv2.IMREAD_UNCHANGED)[v, u]
        want_sem, want_inst = scene_labels_at(scene, pts)
        # Points on junctions of touching parts may go either way.
        assert (sem == want_sem).mean() > 0.97 and (inst == want_inst).mean() > 0.97
        for j in np.unique(inst):
            if j:
                assert np.all(sem[inst == j] == by_inst[int(j)])
        assert np.all(inst[np.isin(sem, [1, 2, CEILING_ID])] == 0)


def test_cameras_inside_room_and_out_of_furniture():
    for s in range(6):
        scene, poses = build_scene_description(s, s, "default", 150)
        eye = poses[:, :3, 3]
        assert points_in_polygon(eye[:, :2], scene.room.polygon).all()
        assert (eye[:, 2] > 0.8).all() and (eye[:, 2] < scene.room.height - 0.2).all()
        assert scene_sdf(scene, eye).min() > 0.25
        for p in scene.parts:  # not above/below any footprint either
            c, sn = math.cos(p.yaw), math.sin(p.yaw)
            d = eye[:, :2] - np.asarray(p.center[:2])
            lx, ly = c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]
            assert not ((np.abs(lx) < p.size[0] / 2 + 0.2)
                        & (np.abs(ly) < p.size[1] / 2 + 0.2)).any()


def test_keyframe_rule_selects_every_few_frames():
    rates = []
    for s in range(4):
        _, poses = build_scene_description(s, 40 + s, "default", 240)
        rates.append(len(keyframes(poses)) / len(poses))
        k = scene_intrinsics(PRESETS["default"], s, 40 + s)
        assert abs(k.fx - 577.87) < 30 and abs(k.cx - 319.5) < 5
    assert 1 / 10 < np.mean(rates) < 1 / 2, rates


def test_cli_make_data(tmp_path, capsys):
    from pipeline.cli import main

    out = tmp_path / "data"
    code = main(["make-data", "--out", str(out), "--scenes", "1", "--frames", "2",
                 "--preset", "tiny"])
    assert code == 0
    assert (out / "scene0000_00" / "scene.json").exists()
    assert len(list((out / "scene0000_00" / "color").iterdir())) == 2
    capsys.readouterr()
    for bad in (["--scenes", "0"], ["--scenes", "x"], ["--preset", "nope", "--scenes", "1"]):
        assert main(["make-data", "--out", str(out), *bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error" in err
    # --help names every preset there is.
    with pytest.raises(SystemExit):
        main(["make-data", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert all(name in text for name in PRESETS), text


def test_keyframes_only_writes_the_keyframes_under_their_ids(tmp_path):
    from eprecon.data.readers import open_sequence
    from eprecon.data.synthetic import build_scene_description, generate_scene

    cfg = replace(SMALL, keyframes_only=True, video=False)
    path = generate_scene(tmp_path, 1, frames=24, seed=5, preset=cfg)
    _, poses = build_scene_description(5, 1, cfg, 24)
    expected = keyframes(poses)
    written = sorted(int(p.stem) for p in (path / "color").glob("*.jpg"))
    assert written == expected.tolist() and 1 < len(written) < 24
    assert not (path / "video.mp4").exists()
    frames = list(open_sequence(path))
    assert [f.extras["frame_id"] for f in frames] == written
    np.testing.assert_allclose(frames[-1].world_from_cam, poses[written[-1]], atol=1e-6)
