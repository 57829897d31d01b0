"""The upper bound every model is compared to: ground-truth depth fused into a TSDF.

For each scene: its ground truth is built (`eprecon.data.groundtruth`), its depth maps are
fused at 4 cm (max depth 3 m, truncation 3 voxels), the mesh is extracted from observed
voxels only and labelled from the ground-truth semantic / instance volumes, and the
result is scored by `eprecon eval` exactly as a model's prediction would be.

    python benchmarks/tsdf_upper_bound.py SCENE_DIR [SCENE_DIR ...] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def upper_bound_prediction(scene_dir: Path, out_dir: Path, voxel_size_m: float = 0.04,
                           max_depth_m: float = 3.0) -> Path:
    from eprecon.data.groundtruth import GroundTruthConfig, build_scene_gt
    from eprecon.data.readers import open_sequence
    from eprecon.eval.evaluate import save_prediction
    from eprecon.geometry.mesh import extract_mesh, transfer_voxel_attributes
    from eprecon.geometry.tsdf import TSDFVolume, integrate

    gt = build_scene_gt(scene_dir, GroundTruthConfig(voxel_size_m=voxel_size_m))
    fine = gt.levels[-1]
    vol = TSDFVolume.empty(fine.grid, 3 * voxel_size_m)
    for frame in open_sequence(scene_dir):
        k = (frame.depth_intrinsics or frame.intrinsics).matrix(torch.float64)
        vol = integrate(vol, torch.from_numpy(frame.depth_m), k,
                        torch.from_numpy(frame.world_from_cam), max_depth_m=max_depth_m,
                        inplace=True)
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
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from eprecon.eval.evaluate import EvalConfig, evaluate_many, write_metrics
    from eprecon.eval.report import format_table

    pairs = []
    for scene in args.scenes:
        t = time.perf_counter()
        pred = upper_bound_prediction(scene, args.out)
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
