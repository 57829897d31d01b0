"""The pipeline's structural ceiling: ground truth in place of the network, fused as its
output is, and scored.

For each fragment of a scene (the same keyframes, windows and FBVs as `eprecon run`), the
fine level's output is replaced by the ground-truth TSDF of the FBV's voxels that one of
the fragment's views sees (within `max_depth_m`) and that lie in the surface band
(|TSDF| < 1), every one called occupied; `eprecon.fusion` fuses those fragments exactly as
it fuses the network's, and the scene mesh is scored by `eprecon eval` (geometry only: no
labels are given). What it measures: how much of a room the FBV placement, the in-view
test, the fusion and the meshing can reconstruct at all. `tsdf_upper_bound.py` is the
other ceiling (ground-truth depth TSDF-fused over the whole room, with labels).

    python benchmarks/fragment_ceiling.py data/train/scene0031_00 data/train/scene0004_00
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch


def fragment_ceiling(scene_dir: Path, net, out_dir: Path) -> Path:
    """Fuse one scene's ground-truth fragments; returns the prediction folder written."""
    from eprecon.data.readers import open_sequence
    from eprecon.eval.evaluate import save_prediction
    from eprecon.fusion.mesh import extract_scene_mesh
    from eprecon.fusion.scene import FragmentResult, SceneConfig, empty_scene, fuse
    from eprecon.inference import (
        InferenceConfig,
        fragment_input,
        instance_list,
        keyframe_windows,
        views_of_reader,
        window_fbv,
    )
    from eprecon.model.projection import project_to_views
    from eprecon.model.types import LevelOutput

    gt = np.load(scene_dir / "gt" / "volumes_4cm.npz")
    tsdf, observed = gt["tsdf"].astype(np.float32), gt["observed"]
    origin, size = np.asarray(gt["origin_m"]), float(gt["voxel_size_m"])
    if abs(size - net.config.voxel_size_m) > 1e-9:
        raise SystemExit(f"{scene_dir}: ground truth at {size} m, the model's fine voxel is "
                         f"{net.config.voxel_size_m} m")
    reader = open_sequence(scene_dir, load_depth=False, load_labels=False)
    views = views_of_reader(reader)
    cfg = InferenceConfig(fbv_z_min_m=-0.2 if reader.up_axis == "+z" else None,
                          scene=SceneConfig(voxel_size_m=size))
    scene = empty_scene(cfg.scene)
    dims = torch.tensor(tsdf.shape)
    for i, window in enumerate(keyframe_windows(views, cfg)):
        fbv = window_fbv(window, net, cfg)
        inp = fragment_input(window, fbv, net.config.image_size, i, "cpu")
        local = fbv.all_indices()
        # The FBV's origin lies on the fine lattice the ground truth shares.
        shift = np.round((np.asarray(fbv.origin_m) - origin) / size).astype(np.int64)
        g = local + torch.from_numpy(shift)
        inside = ((g >= 0) & (g < dims)).all(1)
        local, g = local[inside], g[inside]
        t = torch.from_numpy(tsdf[g[:, 0], g[:, 1], g[:, 2]])
        keep = torch.from_numpy(observed[g[:, 0], g[:, 1], g[:, 2]]) & (t.abs() < 1)
        seen = project_to_views(fbv.centers(local).float(), inp.world_from_cam,
                                inp.intrinsics, inp.image_size, 1, net.config.max_depth_m)
        keep &= seen.valid.any(0)
        local, t = local[keep], t[keep]
        level = LevelOutput(fbv, local, torch.zeros(len(local), 1),
                            torch.full((len(local),), 10.0), t)
        scene, _ = fuse(scene, FragmentResult(fbv, level, None, i))
    return save_prediction(out_dir / scene_dir.name, extract_scene_mesh(scene),
                           instance_list(scene))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", type=Path, nargs="+", help="scene folders with gt/")
    parser.add_argument("--checkpoint", type=Path,
                        default=Path("weights/eprecon_cpu.safetensors"),
                        help="the model whose FBV, image size and depth range are used")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from eprecon.eval.evaluate import EvalConfig, evaluate_many
    from eprecon.eval.report import format_table
    from eprecon.inference import load_model

    net = load_model(args.checkpoint)
    with tempfile.TemporaryDirectory(prefix="eprecon_ceiling_") as tmp:
        pairs = [(fragment_ceiling(s, net, Path(tmp)), s) for s in args.scenes]
        evals, summary = evaluate_many(pairs, EvalConfig())
    print(format_table([e.row for e in evals], summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
