"""Fragment datasets: order, rank split, resizing, and exact, pose-consistent augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eprecon.data.frames import DataError
from eprecon.data.readers import open_sequence
from eprecon.data.readers.common import read_depth
from eprecon.data.readers.scannet import read_scannet_pose
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.types import lattice_offset
from eprecon.train.dataset import (
    AugmentConfig,
    ColorJitter,
    FragmentDataset,
    SceneTransform,
    draw_color_jitter,
)
from tests.train import tiny_dataset

SIZE = (48, 64)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


def test_sequences_keep_fragments_in_order_and_shuffle_scenes_per_epoch(data):
    ds = FragmentDataset(data, "train", SIZE, AugmentConfig(), seed=0)
    seqs = ds.scene_sequences()
    assert [s for s, _ in seqs] == ds.scenes and len(ds.scenes) >= 2
    assert all(f == list(range(len(f))) for _, f in seqs)
    assert len(ds) == sum(len(f) for _, f in seqs)
    orders = set()
    for epoch in range(8):
        seq = ds.epoch_sequence(epoch)
        assert seq == ds.epoch_sequence(epoch)  # a function of (seed, epoch)
        assert len(seq) == len(ds)
        # Each scene appears as one contiguous run of its fragments in order.
        runs = [(s, [f for t, f in seq if t == s]) for s in dict.fromkeys(t for t, _ in seq)]
        assert [p for s, fr in runs for p in ((s, f) for f in fr)] == seq
        assert all(fr == dict(seqs)[s] for s, fr in runs)
        orders.add(tuple(s for s, _ in runs))
    assert len(orders) > 1  # scenes are shuffled between epochs
    plain = FragmentDataset(data, "train", SIZE, None)
    assert {tuple(dict.fromkeys(s for s, _ in plain.epoch_sequence(e))) for e in range(4)} == {
        tuple(plain.scenes)}


def test_ranks_take_disjoint_scenes_and_equal_lengths(data):
    ds = FragmentDataset(data, None, SIZE, AugmentConfig(), seed=3)
    assert len(ds.scenes) == 4  # split=None: every scene with ground truth
    for epoch in range(3):
        a, b = ds.epoch_sequence(epoch, 0, 2), ds.epoch_sequence(epoch, 1, 2)
        assert len(a) == len(b) > 0
        assert not {s for s, _ in a} & {s for s, _ in b}
    with pytest.raises(ValueError):
        ds.epoch_sequence(0, 2, 2)


def test_sample_is_resized_with_scaled_intrinsics_and_stored_poses(data):
    ds = FragmentDataset(data, "train", SIZE, None)
    scene, frags = ds.scene_sequences()[0]
    s = ds.load(scene, frags[-1])
    v = len(s.frame_ids)
    assert s.input.images.shape == (v, 3, *SIZE) and s.input.images.dtype == torch.float32
    assert 0 <= float(s.input.images.min()) and float(s.input.images.max()) <= 1
    k = open_sequence(data / scene).intrinsics.resized(SIZE[1], SIZE[0])
    torch.testing.assert_close(s.input.intrinsics, k.matrix().expand(v, 3, 3))
    for i, fid in enumerate(s.frame_ids):
        pose = read_scannet_pose(data / scene / "pose" / f"{fid}.txt")
        torch.testing.assert_close(s.input.world_from_cam[i], torch.from_numpy(pose).float())
    assert np.array_equal(s.transform, np.eye(4))
    for t, f in zip(s.targets, ds.levels):
        g = s.input.fbv.coarser(f)
        assert t.tsdf.shape == g.dims and t.tsdf.dtype == torch.float32
        assert t.observed.dtype == torch.bool and t.semantic.dtype == torch.int64
        assert t.instance.dtype == torch.int64
    assert s.targets[-1].occupied.any()
    again = ds[len(frags) - 1]
    assert again.scene == scene and torch.equal(again.input.images, s.input.images)


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_scene_transform_maps_voxel_centres_onto_voxel_centres(turns):
    grid = VoxelGrid((0.64, -0.32, 0.0), 0.04, (8, 12, 4))  # not square: dims swap
    tf = SceneTransform(turns, pivot=(3, -2, 0), shift=(1, -4, 0), lattice_m=0.16)
    new = tf.apply_grid(grid)
    assert new.dims == ((12, 8, 4) if turns % 2 else (8, 12, 4))
    lattice_offset(new.coarser(4))  # the new grid lies on every level's lattice
    old_index = np.arange(grid.num_voxels).reshape(grid.dims)
    moved = tf.apply_volume(old_index)
    assert moved.shape == new.dims
    new_centres = new.centers(dtype=torch.float64).numpy()
    old_centres = grid.centers(dtype=torch.float64).numpy()[moved.reshape(-1)]
    m = tf.matrix()
    mapped = old_centres @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(mapped, new_centres, atol=1e-9)


def _depth_points(sample, data, view: int) -> np.ndarray:
    """(N, 4) homogeneous camera-frame points of a keyframe's depth map, metres."""
    k = open_sequence(data / sample.scene).depth_intrinsics
    d = read_depth(data / sample.scene / "depth" / f"{sample.frame_ids[view]}.png", 1000.0)
    rows, cols = np.nonzero(d > 0)
    z = d[rows, cols].astype(np.float64)
    return np.stack([(cols - k.cx) / k.fx * z, (rows - k.cy) / k.fy * z, z, np.ones_like(z)],
                    1)


def _tsdf_at(sample, world: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """|fine tsdf| at world points (1 where unobserved) and which points are in the FBV."""
    ijk, inside = sample.input.fbv.index_of(torch.from_numpy(world[:, :3]))
    fine = sample.targets[-1]
    out = torch.ones(len(world))
    c = ijk[inside]
    vals = fine.tsdf[c[:, 0], c[:, 1], c[:, 2]].abs()
    out[inside] = torch.where(fine.observed[c[:, 0], c[:, 1], c[:, 2]], vals, 1.0)
    return out, inside


def test_augmented_targets_agree_with_poses_and_depth(data):
    aug = FragmentDataset(data, "train", SIZE, AugmentConfig(max_shift_m=1.0), seed=0)
    plain = FragmentDataset(data, "train", SIZE, None)
    scene, fragments = aug.scene_sequences()[-1]
    seen_turns = set()
    for epoch in range(6):
        tf = aug.scene_transform(scene, epoch)
        seen_turns.add(tf.quarter_turns)
        for index in (fragments[0], fragments[-1]):
            s, p = aug.load(scene, index, epoch), plain.load(scene, index)
            np.testing.assert_allclose(s.transform, tf.matrix())
            for view in (0, len(s.frame_ids) - 1):
                cam = _depth_points(s, data, view)
                # The depth points inside the stored fragment's FBV ...
                ref, inside = _tsdf_at(p, cam @ p.input.world_from_cam[view].double().numpy().T)
                assert inside.sum() > 100 and float(ref[inside].median()) < 0.34
                cam = cam[inside.numpy()]
                # ... placed with the augmented pose, land inside the augmented FBV, in
                # the truncation band of the augmented targets, exactly as before ...
                pose = s.input.world_from_cam[view].double().numpy()
                got, moved_in = _tsdf_at(s, cam @ pose.T)
                assert bool(moved_in.all()), (epoch, index, tf)
                # (float32 poses: a point on a voxel face may fall to the other side)
                assert float((got == ref[inside]).float().mean()) > 0.99
                if not tf.is_identity:
                    # ... and would not with the un-augmented pose.
                    wrong, _ = _tsdf_at(s, cam @ p.input.world_from_cam[view].double().numpy().T)
                    assert float(wrong.median()) > 0.5, (epoch, index, tf)
    assert seen_turns & {1, 3}, seen_turns  # odd quarter turns were exercised


def test_augmentation_is_seeded_per_scene_and_epoch_and_leaves_global_rng_alone(data):
    ds = FragmentDataset(data, "train", SIZE, AugmentConfig(), seed=5)
    scene = ds.scenes[0]
    before = torch.get_rng_state()
    a = ds.load(scene, 0, epoch=2)
    b = ds.load(scene, 0, epoch=2)
    assert torch.equal(torch.get_rng_state(), before)
    assert torch.equal(a.input.images, b.input.images)
    assert torch.equal(a.input.world_from_cam, b.input.world_from_cam)
    # One geometric transform for every fragment of a scene (the scene state carried
    # between fragments must stay in one world frame).
    last = ds.load(scene, ds.scene_sequences()[0][1][-1], epoch=2)
    assert np.array_equal(last.transform, a.transform)
    others = {ds.scene_transform(scene, e) for e in range(6)}
    assert len(others) > 1
    plain = FragmentDataset(data, "train", SIZE, None).load(scene, 0)
    assert not torch.equal(plain.input.images, a.input.images)  # colour jitter applied


def test_color_jitter_stays_in_range_and_identity_is_identity():
    g = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 8, 10, generator=g)
    assert torch.allclose(ColorJitter().apply(images), images, atol=1e-6)
    cfg = AugmentConfig(brightness=0.5, contrast=0.5, saturation=0.5, hue=0.1)
    jitter = draw_color_jitter(cfg, torch.Generator().manual_seed(1))
    out = jitter.apply(images)
    assert out.shape == images.shape and float(out.min()) >= 0 and float(out.max()) <= 1
    assert 0.5 <= jitter.brightness <= 1.5 and abs(jitter.hue) <= 0.1
    grey = torch.full((1, 3, 4, 4), 0.5)
    # Hue and saturation leave greys grey (they act on chroma only).
    shifted = ColorJitter(hue=0.25, saturation=1.4).apply(grey)
    torch.testing.assert_close(shifted, grey, atol=1e-5, rtol=0)
    with pytest.raises(ValueError):
        AugmentConfig(brightness=1.5)


def test_missing_ground_truth_or_splits_is_a_data_error(data, tmp_path):
    with pytest.raises(DataError, match="splits"):
        FragmentDataset(tmp_path, "train", SIZE)
    (tmp_path / "scene0000_00").mkdir()
    (tmp_path / "splits.json").write_text('{"train": ["scene0000_00"], "val": [], "test": []}')
    with pytest.raises(DataError, match="make-gt"):
        FragmentDataset(tmp_path, "train", SIZE)
    assert len(FragmentDataset(tmp_path, "val", SIZE)) == 0


def test_view_depth_is_loaded_only_when_asked_and_matches_the_depth_images(data):
    plain = FragmentDataset(data, "train", SIZE, AugmentConfig())
    ds = FragmentDataset(data, "train", SIZE, AugmentConfig(), load_depth=True)
    scene, frags = ds.scene_sequences()[0]
    assert plain.load(scene, frags[0]).view_depth_m is None
    s = ds.load(scene, frags[0], epoch=1)  # augmented: per-camera depth is unchanged
    v = len(s.frame_ids)
    assert s.view_depth_m is not None
    assert s.view_depth_m.shape == (v, 1, SIZE[0] // 4, SIZE[1] // 4)
    assert s.view_depth_m.dtype == torch.float32
    d = read_depth(data / scene / "depth" / f"{s.frame_ids[0]}.png", 1000.0)
    # Nearest-neighbour resize: every value is one of the image's values (no blending
    # across depth edges), in metres.
    vals = s.view_depth_m[0, 0].numpy()
    assert np.isin(vals, d).all() and vals.max() > 0.1


@pytest.mark.parametrize("folder", ["depth", "label"])
def test_unreadable_depth_or_label_image_is_a_data_error(data, tmp_path, folder):
    import shutil

    load = {"load_depth": True} if folder == "depth" else {"load_labels": True}
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    ds = FragmentDataset(copy, "train", SIZE, None, **load)
    scene, frags = ds.scene_sequences()[0]
    fid = ds.load(scene, frags[0]).frame_ids[0]
    (copy / scene / folder / f"{fid}.png").write_bytes(b"not a png")
    ds = FragmentDataset(copy, "train", SIZE, None, **load)
    with pytest.raises(DataError, match=folder):
        ds.load(scene, frags[0])


def test_view_depth_from_a_depth_camera_of_another_field_of_view(data, tmp_path):
    """Depth stored with its own intrinsics (ScanNet's 640 x 480 depth camera beside its
    1296 x 968 colour camera) lands on the colour camera's grid: here a depth image with
    a 12-pixel border more on every side, which a plain resize would squeeze."""
    import shutil

    import cv2

    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    ds0 = FragmentDataset(data, "train", SIZE, None, load_depth=True)
    scene, frags = ds0.scene_sequences()[0]
    want = ds0.load(scene, frags[0]).view_depth_m
    pad = 12
    k_path = copy / scene / "intrinsic" / "intrinsic_depth.txt"
    k = np.loadtxt(k_path)
    k[0, 2] += pad
    k[1, 2] += pad
    np.savetxt(k_path, k)
    for png in (copy / scene / "depth").glob("*.png"):
        d = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(png), cv2.copyMakeBorder(d, pad, pad, pad, pad, cv2.BORDER_CONSTANT,
                                                 value=0))
    got = FragmentDataset(copy, "train", SIZE, None, load_depth=True).load(
        scene, frags[0]).view_depth_m
    assert got.shape == want.shape
    close = (got - want).abs() < 0.05
    assert close.float().mean() > 0.9  # the same depths, up to pixels at depth edges


def test_view_semantic_is_loaded_only_when_asked_and_matches_the_label_images(data):
    import cv2

    from eprecon.data.labels import SCANNET20_IDS

    plain = FragmentDataset(data, "train", SIZE, AugmentConfig())
    ds = FragmentDataset(data, "train", SIZE, AugmentConfig(), load_labels=True)
    scene, frags = ds.scene_sequences()[0]
    assert plain.load(scene, frags[0]).view_semantic is None
    s = ds.load(scene, frags[0], epoch=1)  # augmented: per-camera labels are unchanged
    v = len(s.frame_ids)
    assert s.view_semantic is not None and s.view_depth_m is None
    assert s.view_semantic.shape == (v, SIZE[0] // 4, SIZE[1] // 4)
    assert s.view_semantic.dtype == torch.int64
    sem = s.view_semantic.numpy()
    assert sem.min() >= -1 and sem.max() < len(SCANNET20_IDS)
    assert (sem >= 0).mean() > 0.3  # walls, floor and furniture have benchmark classes
    # The label image (NYU40 ids in generated scenes), nearest-resized, through the
    # benchmark's ids: the same training ids.
    raw = cv2.imread(str(data / scene / "label" / f"{s.frame_ids[0]}.png"),
                     cv2.IMREAD_UNCHANGED)
    small = cv2.resize(raw, (SIZE[1] // 4, SIZE[0] // 4), interpolation=cv2.INTER_NEAREST)
    lut = np.full(65536, -1)
    lut[list(SCANNET20_IDS)] = np.arange(len(SCANNET20_IDS))
    assert (lut[small] == sem[0]).mean() > 0.9  # up to pixels at label edges
