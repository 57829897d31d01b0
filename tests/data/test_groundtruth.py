"""Ground truth: scene grid and fragment crops, exact TSDF, observed mask, labels (exact
and from the annotated mesh), files, resume, splits and the make-gt command."""

import json
import shutil

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement
from scipy.spatial import cKDTree

from eprecon.data.frames import DataError
from eprecon.data.groundtruth import (
    GroundTruthConfig,
    crop,
    exact_sdf_levels,
    fill_band_labels,
    find_label_files,
    fragment_targets,
    gt_is_complete,
    load_scene_gt,
    make_ground_truth,
    make_splits,
    read_vertex_labels,
    vote_voxel_labels,
)
from eprecon.data.readers import open_sequence
from eprecon.data.synthetic import generate_scene, load_scene, scene_sdf
from eprecon.data.synthetic.scene import part_sdf
from eprecon.eval.geometry import sample_surface
from eprecon.geometry.camera import project_points
from eprecon.geometry.mesh import extract_mesh
from eprecon.geometry.ply import read_ply
from eprecon.geometry.volume import VoxelGrid

# Few keyframes in 12 frames: fragments of 2 so that the scene has some.
CFG = GroundTruthConfig(fragment_size=2, min_fragment_size=2)
CHAIR = 5


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # Fusion runs many small torch ops; on 2 cores shared with other jobs, 2 threads wait on
    # each other at every op (10x slower here). Results do not depend on the thread count.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data(tmp_path_factory, one_thread):
    """A dataset of one generated scene (with a chair in view) and its copy without
    scene.json, which is then a 'ScanNet' scene: depth, poses and annotated mesh."""
    root = tmp_path_factory.mktemp("gt") / "data"
    syn = generate_scene(root, 3, frames=12, seed=2, preset="tiny")
    mesh_scene = root / "scene0103_00"
    shutil.copytree(syn, mesh_scene)
    (mesh_scene / "scene.json").unlink()
    run = make_ground_truth(root, progress=False, config=CFG)
    return {"root": root, "syn": syn, "mesh": mesh_scene, "run": run,
            "gt": load_scene_gt(syn), "gt_mesh": load_scene_gt(mesh_scene)}


def test_run_writes_every_scene_and_the_files(data):
    run = data["run"]
    assert [p.parent.name for p in run.made] == ["scene0003_00", "scene0103_00"]
    gt_dir = data["syn"] / "gt"
    names = {p.name for p in gt_dir.iterdir()}
    assert names == {"gt.json", "fragments.json", "volumes_16cm.npz", "volumes_8cm.npz",
                     "volumes_4cm.npz"}
    info = json.loads((gt_dir / "gt.json").read_text())
    assert info["complete"] and info["source"]["kind"] == "synthetic"
    assert info["config"]["fragment_size"] == 2 and info["counts"]["frames"] == 12
    assert info["counts"]["fragments"] == len(data["gt"].fragments) >= 1
    assert json.loads((data["mesh"] / "gt" / "gt.json").read_text())["source"]["kind"] == "fused"
    gt = data["gt"]
    assert [lv.grid.voxel_size_m for lv in gt.levels] == pytest.approx([0.16, 0.08, 0.04])
    assert [lv.trunc_m for lv in gt.levels] == pytest.approx([0.48, 0.24, 0.12])
    fine = gt.levels[-1]
    assert fine.tsdf.dtype == np.float16 and fine.observed.dtype == np.bool_
    assert fine.semantic.dtype == np.uint16 and fine.instance.dtype == np.int32
    assert np.abs(fine.tsdf.astype(np.float32)).max() <= 1.0


def test_scene_grid_is_on_the_lattice_and_fragments_are_exact_crops(data):
    gt = data["gt"]
    fine = gt.levels[-1].grid
    steps = np.asarray(fine.origin_m) / 0.32
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert all(d % 8 == 0 for d in fine.dims)
    for level in gt.levels:
        assert level.grid.origin_m == fine.origin_m
    reached_outside = False
    for frag in gt.fragments:
        assert frag.fbv.dims == (96, 96, 96) and frag.fbv.voxel_size_m == pytest.approx(0.04)
        for li, (factor, level) in enumerate(zip(gt.config.levels, gt.levels)):
            grid = frag.fbv.coarser(factor)
            assert grid.offset_in(level.grid) == frag.offsets[li]
            t = fragment_targets(gt, frag.index, li)
            assert t["grid"] == grid and t["tsdf"].shape == grid.dims
            assert t["tsdf"].dtype == np.float32
            o = np.asarray(frag.offsets[li])
            ijk = np.stack(np.meshgrid(*[np.arange(d) for d in grid.dims], indexing="ij"),
                           -1).reshape(-1, 3)
            src = ijk + o
            inside = ((src >= 0) & (src < level.grid.dims)).all(1)
            reached_outside |= not inside.all()
            s, d = src[inside], ijk[inside]
            for name in ("tsdf", "observed", "semantic", "instance"):
                np.testing.assert_array_equal(
                    t[name][d[:, 0], d[:, 1], d[:, 2]],
                    getattr(level, name)[s[:, 0], s[:, 1], s[:, 2]].astype(t[name].dtype))
            out = ijk[~inside]
            assert not t["observed"][out[:, 0], out[:, 1], out[:, 2]].any()
            assert (t["tsdf"][out[:, 0], out[:, 1], out[:, 2]] == 1).all()
            # The same world point in the FBV and in the scene grid.
            np.testing.assert_allclose(grid.centers(torch.tensor([[0, 0, 0]]))[0].numpy(),
                                       level.grid.centers(torch.tensor([list(o)]))[0].numpy(),
                                       atol=1e-6)
    assert reached_outside  # the 3.84 m FBVs reach past this small room's grid


def test_crop_pads_outside():
    vol = np.arange(24).reshape(2, 3, 4)
    out = crop(vol, (-1, 1, 2), (3, 3, 3), -7, np.int64)
    assert out.shape == (3, 3, 3)
    np.testing.assert_array_equal(out[1:, :2, :2], vol[:, 1:, 2:])
    assert (out[0] == -7).all() and (out[:, 2] == -7).all() and (out[:, :, 2] == -7).all()
    assert (crop(vol, (5, 0, 0), (2, 2, 2), 0, np.int64) == 0).all()


def test_exact_tsdf_surface_matches_the_scene_mesh(data):
    gt = data["gt"]
    fine = gt.levels[-1]
    mesh = extract_mesh(fine.tsdf.astype(np.float32), fine.observed, fine.grid)
    assert mesh.num_faces > 2000
    scene = load_scene(data["syn"])
    # Distance of the gt surface to the exact scene surface ...
    dist = np.abs(scene_sdf(scene, mesh.vertices.astype(np.float64)))
    assert np.percentile(dist, 95) < 0.01 and dist.max() < 0.03, np.percentile(dist, [50, 95])
    # ... and to the generator's own mesh file (its faces near the gt surface, sampled
    # every 5 mm).
    ref = read_ply(data["syn"] / "scene0003_00_vh_clean_2.ply")
    near, _ = cKDTree(mesh.vertices).query(ref.vertices, distance_upper_bound=0.15)
    ref = ref.select_faces(np.isfinite(near)[ref.faces].any(1))
    d_mesh, _ = cKDTree(sample_surface(ref, spacing_m=0.005, oversample=2)).query(
        mesh.vertices)
    assert np.median(d_mesh) < 0.01 and np.percentile(d_mesh, 95) < 0.01


def test_exact_tsdf_values_and_pruning(data):
    gt = data["gt"]
    scene = load_scene(data["syn"])
    rng = np.random.default_rng(0)
    for level in gt.levels:
        ijk = torch.from_numpy(np.stack([rng.integers(0, d, 4000) for d in level.grid.dims], 1))
        sdf = scene_sdf(scene, level.grid.centers(ijk, torch.float64).numpy())
        t = level.tsdf[ijk[:, 0], ijk[:, 1], ijk[:, 2]].astype(np.float64)
        np.testing.assert_allclose(t, np.clip(sdf / level.trunc_m, -1, 1), atol=1e-3)
    # Pruned coarse-to-fine evaluation equals evaluating every voxel.
    grids = tuple(lv.grid for lv in gt.levels[:2])
    truncs = tuple(lv.trunc_m for lv in gt.levels[:2])
    pruned = exact_sdf_levels(lambda p: scene_sdf(scene, p), grids, truncs, 1 << 15)
    for grid, trunc, values in zip(grids, truncs, pruned):
        full = scene_sdf(scene, grid.centers(dtype=torch.float64).numpy()).reshape(grid.dims)
        np.testing.assert_allclose(np.clip(values / trunc, -1, 1), np.clip(full / trunc, -1, 1),
                                   atol=1e-6)


def test_observed_only_where_the_cameras_saw(data):
    fine = data["gt"].levels[-1]
    reader = open_sequence(data["syn"], load_labels=False)
    frames = list(reader)
    k = frames[0].depth_intrinsics
    poses = torch.from_numpy(np.stack([f.world_from_cam for f in frames]))
    obs = np.argwhere(fine.observed)
    assert 0.005 < len(obs) / fine.observed.size < 0.5
    proj = project_points(fine.grid.centers(torch.from_numpy(obs), torch.float64), poses,
                          k.matrix(torch.float64), (k.height, k.width))
    reach = proj.in_image & (proj.depth <= 3.0 + fine.trunc_m)
    assert bool(reach.any(0).all())  # every observed voxel lies in some view's frustum
    # Voxels holding measured surface points were observed.
    f = frames[5]
    v, u = np.nonzero((f.depth_m > 0) & (f.depth_m < 2.5))
    sel = np.random.default_rng(1).choice(len(v), 2000, replace=False)
    z = f.depth_m[v[sel], u[sel]].astype(np.float64)
    p_cam = np.stack([(u[sel] - k.cx) / k.fx * z, (v[sel] - k.cy) / k.fy * z, z], 1)
    p = p_cam @ f.world_from_cam[:3, :3].T + f.world_from_cam[:3, 3]
    ijk, inside = fine.grid.index_of(torch.from_numpy(p))
    ijk = ijk[inside].numpy()
    assert fine.observed[ijk[:, 0], ijk[:, 1], ijk[:, 2]].mean() > 0.97


def test_labels_of_generated_scene(data):
    gt = data["gt"]
    scene = load_scene(data["syn"])
    fine = gt.levels[-1]
    chairs = [p for p in scene.parts if p.label == CHAIR]
    assert chairs
    band = np.abs(fine.tsdf.astype(np.float32)) < 1
    ijk = np.argwhere(band)
    centres = fine.grid.centers(torch.from_numpy(ijk), torch.float64).numpy()
    sdf = scene_sdf(scene, centres)
    checked = 0
    for part in chairs:
        d = part_sdf(part, centres)
        near = (np.abs(d) < 0.02) & (d <= sdf + 1e-9)  # the chair is the nearest surface
        sel = ijk[near]
        checked += len(sel)
        assert (fine.semantic[sel[:, 0], sel[:, 1], sel[:, 2]] == CHAIR).all()
        assert (fine.instance[sel[:, 0], sel[:, 1], sel[:, 2]] == part.instance).all()
    assert checked > 50
    for level in gt.levels:
        stuff = np.isin(level.semantic, [1, 2, 22])
        assert stuff.any() and (level.instance[stuff] == 0).all()
        off_band = np.abs(level.tsdf.astype(np.float32)) >= 1
        assert (level.semantic[off_band] == 0).all() and (level.instance[off_band] == 0).all()
        assert (level.semantic[~off_band] > 0).all()  # every band voxel has a surface label


def test_mesh_labels_agree_with_the_generator(data):
    exact, fused = data["gt"], data["gt_mesh"]
    assert fused.info["source"]["labels"]["labels_ply"].endswith("_vh_clean_2.labels.ply")
    for a, b in zip(exact.levels, fused.levels):
        assert a.grid == b.grid
        np.testing.assert_array_equal(a.observed, b.observed)  # same depth fused
        # Fused: labels exactly on the observed band.
        band = b.observed & (np.abs(b.tsdf.astype(np.float32)) < 1)
        assert (b.semantic[~band] == 0).all() and (b.instance[~band] == 0).all()
        assert (b.semantic[band] > 0).mean() > 0.99
        both = (a.semantic > 0) & (b.semantic > 0)
        assert both.sum() > 500
        assert (a.semantic[both] == b.semantic[both]).mean() > 0.9
        # objectId + 1 is the generator's instance id.
        assert (a.instance[both] == b.instance[both]).mean() > 0.9
        stuff = np.isin(b.semantic, [1, 2, 22])
        assert (b.instance[stuff] == 0).all()
    fine = fused.levels[-1]
    assert (fine.semantic == CHAIR).any()
    assert set(np.unique(fine.instance[fine.semantic == CHAIR])) <= {
        p.instance for p in load_scene(data["syn"]).parts if p.label == CHAIR}


def test_vote_known_answers():
    grid = VoxelGrid((0.0, 0.0, 0.0), 1.0, (3, 2, 2))
    pts, sem, ins = [], [], []

    def add(voxel, pairs):
        for s, i in pairs:
            pts.append(np.asarray(voxel) + 0.25 + 0.5 * np.random.default_rng(len(pts)).random(3))
            sem.append(s)
            ins.append(i)

    add((0, 0, 0), [(5, 1), (5, 1), (7, 2)])          # majority
    add((0, 0, 1), [(5, 1), (5, 2), (5, 2)])          # the pair votes, not the class alone
    add((1, 0, 0), [(0, 0), (7, 3)])                  # a tie goes to the labelled pair
    add((1, 1, 0), [(0, 0), (0, 0), (7, 3)])          # unannotated majority stays 0
    add((2, 1, 1), [(9, 0), (8, 0)])                  # a tie of labelled pairs: smallest
    add((5, 0, 0), [(3, 3)])                          # outside the grid: ignored
    lin, s, i = vote_voxel_labels(np.array(pts), np.array(sem), np.array(ins), grid)
    got = {tuple(int(c) for c in np.unravel_index(li, grid.dims)): (int(a), int(b))
           for li, a, b in zip(lin, s, i)}
    assert got == {(0, 0, 0): (5, 1), (0, 0, 1): (5, 2), (1, 0, 0): (7, 3), (1, 1, 0): (0, 0),
                   (2, 1, 1): (8, 0)}
    assert s.dtype == np.uint16 and i.dtype == np.int32 and np.all(np.diff(lin) > 0)


def test_band_holes_take_the_nearest_voted_voxel():
    band = np.zeros((8, 1, 1), bool)
    band[:6] = True
    voted = np.array([0, 5, 7])  # voxel 7 is voted but off the band
    sem, ins = fill_band_labels(band, voted, np.array([3, 4, 9], np.uint16),
                                np.array([1, 2, 5], np.int32), chunk=2)
    np.testing.assert_array_equal(sem[:, 0, 0], [3, 3, 3, 4, 4, 4, 0, 0])
    np.testing.assert_array_equal(ins[:, 0, 0], [1, 1, 1, 2, 2, 2, 0, 0])
    sem, ins = fill_band_labels(band, np.zeros(0, np.int64), np.zeros(0, np.uint16),
                                np.zeros(0, np.int32))
    assert not sem.any() and not ins.any()


def _write_labelled_mesh(scene, labels, segs, groups):
    scene.mkdir(parents=True, exist_ok=True)
    v = np.zeros(len(labels), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("label", "u2")])
    v["x"] = np.arange(len(labels))
    v["label"] = labels
    f = np.zeros(1, dtype=[("vertex_indices", "i4", (3,))])
    f["vertex_indices"] = [0, 1, 2]
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(
        str(scene / "sceneX_vh_clean_2.labels.ply"))
    (scene / "sceneX_vh_clean_2.0.010000.segs.json").write_text(json.dumps({"segIndices": segs}))
    (scene / "sceneX.aggregation.json").write_text(json.dumps({"segGroups": groups}))
    # The high-resolution mesh's aggregation must not be used.
    (scene / "sceneX_vh_clean.aggregation.json").write_text("{}")


def test_vertex_labels_from_scannet_files(tmp_path):
    scene = tmp_path / "sceneX"
    # Vertices: chair (seg 10, object 4), chair (seg 11, object 4), wall (seg 12, object
    # 0), table (seg 13, in objects 7 and 8: the first wins), chair in no group (seg 14).
    _write_labelled_mesh(scene, [5, 5, 1, 7, 5], [10, 11, 12, 13, 14], [
        {"id": 4, "objectId": 4, "segments": [10, 11], "label": "chair"},
        {"id": 0, "objectId": 0, "segments": [12], "label": "wall"},
        {"id": 7, "objectId": 7, "segments": [13], "label": "table"},
        {"id": 8, "objectId": 8, "segments": [13], "label": "table"}])
    files = find_label_files(scene)
    assert files.aggregation.name == "sceneX.aggregation.json"
    v, sem, ins = read_vertex_labels(files, GroundTruthConfig().thing_ids)
    assert v.shape == (5, 3)
    np.testing.assert_array_equal(sem, [5, 5, 1, 7, 5])
    np.testing.assert_array_equal(ins, [5, 5, 0, 8, 0])
    (scene / "sceneX_vh_clean_2.0.010000.segs.json").write_text('{"segIndices": [1, 2]}')
    with pytest.raises(DataError, match="segIndices"):
        read_vertex_labels(files, GroundTruthConfig().thing_ids)


def test_resume_skips_complete_scenes(data):
    gt_json = data["syn"] / "gt" / "gt.json"
    before = gt_json.stat().st_mtime_ns
    again = make_ground_truth(data["root"], progress=False, config=CFG)
    assert again.made == [] and len(again.skipped) == 2
    assert gt_json.stat().st_mtime_ns == before
    assert gt_is_complete(data["syn"] / "gt", CFG)
    assert not gt_is_complete(data["syn"] / "gt", GroundTruthConfig())  # another config
    assert not gt_is_complete(data["root"] / "nothing", CFG)


def test_splits_are_deterministic_and_never_empty(data):
    splits = json.loads((data["root"] / "splits.json").read_text())
    assert sorted(splits["train"] + splits["val"] + splits["test"]) == [
        "scene0003_00", "scene0103_00"]
    names = [f"scene{i:04d}_00" for i in range(300)]
    s = make_splits(names)
    assert s == make_splits(list(reversed(names)))
    assert 0.7 < len(s["train"]) / 300 < 0.9 and 15 < len(s["val"]) < 45
    big = make_splits([*names, "scene0007_01", "scene0007_02"])  # rescans join their room
    home = next(k for k, v in big.items() if "scene0007_00" in v)
    assert {"scene0007_01", "scene0007_02"} <= set(big[home])
    assert {k: [n for n in v if n in names] for k, v in big.items()} == s  # others stay
    for n in (3, 4, 7):
        small = make_splits(names[:n])
        assert all(small[k] for k in ("train", "val", "test")), small
        assert sum(len(v) for v in small.values()) == n
    assert make_splits(names[:2])["train"] or make_splits(names[:2])["test"]


def test_load_errors(tmp_path):
    with pytest.raises(DataError, match="make-gt"):
        load_scene_gt(tmp_path)
    (tmp_path / "gt").mkdir()
    (tmp_path / "gt" / "gt.json").write_text("{not json")
    with pytest.raises(DataError, match=r"gt\.json"):
        load_scene_gt(tmp_path)


def test_cli_make_gt(data, tmp_path, capsys):
    from pipeline.cli import main

    out = tmp_path / "out"
    code = main(["make-gt", "--data", str(data["root"]), "--out", str(out),
                 "--voxel-size-m", "0.08", "--fragment-size", "2"])
    assert code == 0, capsys.readouterr().err
    assert "2 made" in capsys.readouterr().out
    gt = load_scene_gt(out / "scene0003_00")
    assert gt.config.voxel_size_m == 0.08 and gt.config.min_fragment_size == 2
    assert (out / "scene0003_00" / "volumes_32cm.npz").is_file()
    assert (out / "splits.json").is_file()

    empty = tmp_path / "empty"
    empty.mkdir()
    bad = tmp_path / "bad"
    (bad / "scene0000_00" / "color").mkdir(parents=True)
    (bad / "scene0000_00" / "pose").mkdir()
    (bad / "scene0000_00" / "color" / "0.jpg").write_bytes(b"")
    (bad / "scene0000_00" / "pose" / "0.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    for argv, words in (
            ([], "--data is required"),
            (["--data", str(tmp_path / "missing")], "not a folder"),
            (["--data", str(empty)], "no scene folders"),
            (["--data", str(empty), "--workers", "0"], "--workers must be >= 1"),
            (["--data", str(empty), "--voxel-size-m", "big"], "--voxel-size-m must be a number"),
            (["--data", str(empty), "--voxel-size-m", "-1"], "must be positive"),
            (["--data", str(empty), "--fragment-size", "0"], "--fragment-size must be >= 1"),
            (["--data", str(bad)], "no depth images")):
        assert main(["make-gt", *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err and err.startswith("eprecon make-gt:"), err
