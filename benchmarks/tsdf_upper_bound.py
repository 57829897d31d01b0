"""The upper bound every model is compared to: ground-truth depth fused into a TSDF.

For each scene: its ground truth is built (`eprecon.data.groundtruth`), its depth maps are
fused at 4 cm (max depth 3 m, truncation 3 voxels), the mesh is extracted from observed
voxels only and labelled from the ground-truth semantic / instance volumes, and the
result is scored by `eprecon eval` exactly as a model's prediction would be.

With `--depth-from CKPT` the depth maps are instead a model's depth-cue head's (every
frame's image through the backbone and `DepthHead`, stride-4 maps): what plain TSDF
fusion of the cue alone gives, without the 3D network. Its labels are still the ground
truth's, so only its geometry scores mean anything.

    python benchmarks/tsdf_upper_bound.py SCENE_DIR [SCENE_DIR ...] [--out DIR]
    python benchmarks/tsdf_upper_bound.py SCENE_DIR ... --depth-from weights/eprecon_cpu.safetensors
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def _predicted_depth(net, frame) -> tuple[torch.Tensor, torch.Tensor]:
    """(h, w) float64 metres of the model's depth head on one frame, and its (3, 3)
    matrix."""
    from eprecon.inference import resize_view
    from eprecon.model.projection import intrinsics_at_stride

    rgb, k = resize_view(frame.image, frame.intrinsics, net.config.image_size)
    img = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0
    with torch.no_grad():
        depth = net.view_depth(net.encode(img))
    km = intrinsics_at_stride(k.matrix(torch.float64)[None], 4)[0]
    return depth[0, 0].double(), km


def upper_bound_prediction(scene_dir: Path, out_dir: Path, voxel_size_m: float = 0.04,
                           max_depth_m: float = 3.0, net=None) -> Path:
    """`net`: a model with a depth cue whose depth replaces the ground truth's."""
    from eprecon.data.groundtruth import GroundTruthConfig, build_scene_gt
    from eprecon.data.readers import open_sequence
    from eprecon.eval.evaluate import save_prediction
    from eprecon.geometry.mesh import extract_mesh, transfer_voxel_attributes
    from eprecon.geometry.tsdf import TSDFVolume, integrate

    gt = build_scene_gt(scene_dir, GroundTruthConfig(voxel_size_m=voxel_size_m))
    fine = gt.levels[-1]
    vol = TSDFVolume.empty(fine.grid, 3 * voxel_size_m)
    for frame in open_sequence(scene_dir, load_depth=net is None):
        if net is None:
            k = (frame.depth_intrinsics or frame.intrinsics).matrix(torch.float64)
            depth = torch.from_numpy(frame.depth_m)
        else:
            depth, k = _predicted_depth(net, frame)
        vol = integrate(vol, depth, k, torch.from_numpy(frame.world_from_cam),
                        max_depth_m=max_depth_m, inplace=True)
    mesh = extract_mesh(vol.tsdf, vol.observed, fine.grid)
    labels = transfer_voxel_attributes(mesh.vertices, fine.grid, fine.semantic.astype(np.int64))
    inst = transfer_voxel_attributes(mesh.vertices, fine.grid, fine.instance.astype(np.int64))
    mesh = mesh.replace(labels=labels.astype(np.uint16), instances=inst.astype(np.int32))
    return save_prediction(out_dir / scene_dir.name, mesh)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("out/upper_bound"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--depth-from", type=Path, default=None, metavar="CKPT",
                        help="fuse this model's depth-cue depth instead of the ground truth's")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    net = None
    if args.depth_from is not None:
        from eprecon.inference import load_model

        net = load_model(args.depth_from)
        if net.depth_head is None:
            parser.error(f"{args.depth_from}: the model has no depth cue")

    from eprecon.eval.evaluate import EvalConfig, evaluate_many, write_metrics
    from eprecon.eval.report import format_table

    pairs = []
    for scene in args.scenes:
        t = time.perf_counter()
        pred = upper_bound_prediction(scene, args.out, net=net)
        print(f"{scene.name}: fused and labelled in {time.perf_counter() - t:.1f} s")
        pairs.append((pred, scene))
    config = EvalConfig()
    evals, summary = evaluate_many(pairs, config)
    print(format_table([e.row for e in evals], summary))
    write_metrics(args.out / "metrics.json", evals, summary, config)
    print(json.dumps({k: summary[k] for k in ("fscore", "miou", "ap50", "pq")}, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
