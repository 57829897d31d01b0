"""A real sequence, monocular with given poses: `eprecon run` on it as a dataset folder
and, where the folder has them, as a video + poses file, scored against its depth.

Default input: `../shared/data/7scenes_redkitchen` (7-Scenes "redkitchen", Kinect v1, 100
frames, +z up, floor at z = 0; its README says what is where; never part of the product).
`--data` may also be any sequence folder with depth images and poses (e.g.
`../shared/data/icl_nuim_livingroom1`): without a `gt_points.npz` the reference surface
is made the same way from its depth images (pixels 0.1-3 m, every 5th, one point per 2 cm
cell), with the poses as the run used them (`poses.txt`, gravity-aligned where the
source says which way is up). Per input it prints:

- F-score, precision and recall at 5 cm (and Acc / Comp, cm) of the predicted mesh against
  `gt_points.npz`, the surface its depth maps saw (0.1-3 m, one point per 2 cm cell). The
  predicted surface is sampled 2 cm apart and culled to what the cameras saw within 3 m
  (rendered at every pose, 5 cm tolerance), the Atlas / NeuralRecon protocol of
  `eprecon eval`;
- the keyframes' plane-sweep depth against the depth images (abs rel, delta < 1.25, the
  share of depth pixels it covers), monocular: the depth images are only read to score;
- the floor's share labelled floor: of the predicted mesh's surface within 5 cm of the
  floor plane (z = 0), the fraction whose vertices carry the floor class;
- the focal-length scale the run's focal check chose (`pipeline.calibrate`).

    python benchmarks/real_sequence.py [--data DIR] [--out out/real] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / \
    "7scenes_redkitchen"
FLOOR = 2  # NYU40 id


def run_poses(run_dir: Path) -> dict[int, np.ndarray]:
    """{frame index: (4, 4) world_from_cam} of a run's `poses.txt`."""
    out = {}
    for line in (run_dir / "poses.txt").read_text().splitlines():
        values = line.split()
        if len(values) == 17:
            out[int(values[0])] = np.array([float(v) for v in values[1:]]).reshape(4, 4)
    return out


def reference_points(scene_dir: Path, poses: dict[int, np.ndarray], stride_px: int = 5,
                     cell_m: float = 0.02) -> np.ndarray:
    """(N, 3) float32 surface points of a sequence's depth images (0.1-3 m, every
    `stride_px`-th pixel, one per `cell_m` cell), placed by `poses` {index: pose}."""
    from eprecon.data.readers import open_sequence

    chunks = []
    for f in open_sequence(scene_dir, load_depth=True):
        pose = poses.get(f.index)
        if pose is None or f.depth_m is None:
            continue
        k = f.depth_intrinsics or f.intrinsics
        d = np.asarray(f.depth_m, np.float64)[::stride_px, ::stride_px]
        v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]] * stride_px
        ok = (d > 0.1) & (d < 3.0)
        x = (u[ok] - k.cx) / k.fx * d[ok]
        y = (v[ok] - k.cy) / k.fy * d[ok]
        cam = np.stack([x, y, d[ok]], 1)
        chunks.append(cam @ pose[:3, :3].T + pose[:3, 3])
    pts = np.concatenate(chunks)
    _, keep = np.unique(np.floor(pts / cell_m).astype(np.int64), axis=0, return_index=True)
    return pts[np.sort(keep)].astype(np.float32)


def score_mesh(mesh, gt_points: np.ndarray, frames: list, threshold_m: float = 0.05
               ) -> dict[str, float]:
    """Atlas-protocol surface metrics of `mesh` against `gt_points` ((N, 3) metres), the
    prediction culled to what the frames' cameras saw within 3 m."""
    from eprecon.eval.geometry import sample_surface, surface_metrics, visible_points
    from eprecon.eval.raycast import MeshRaycaster

    points = sample_surface(mesh, 0.02, seed=0)
    if points.shape[0] == 0:
        return {"fscore": 0.0, "precision": 0.0, "recall": 0.0, "acc_cm": float("inf"),
                "comp_cm": float("inf")}
    caster = MeshRaycaster(mesh)
    seen = np.zeros(len(points), bool)
    for frame in frames:
        k = frame.intrinsics
        km = k.matrix().numpy().astype(np.float64)
        depth = caster.render_depth(km, frame.world_from_cam, k.height, k.width)
        todo = np.nonzero(~seen)[0]
        hit = visible_points(points[todo], depth[None], km, frame.world_from_cam[None],
                             max_depth_m=3.0, tolerance_m=0.05)
        seen[todo[hit]] = True
    return surface_metrics(points[seen], gt_points.astype(np.float64), threshold_m).to_dict()


def floor_share(mesh, band_m: float = 0.05) -> float:
    """Of the mesh's vertices within `band_m` of z = 0 (the floor), the share labelled
    floor; NaN without such vertices."""
    near = np.abs(mesh.vertices[:, 2]) < band_m
    if not near.any() or mesh.labels is None:
        return float("nan")
    return float(np.mean(mesh.labels[near] == FLOOR))


def keyframe_depth(scene_dir: Path, focal_scale: float = 1.0) -> dict[str, float]:
    """The plane sweep's depth at every keyframe (as `eprecon run` computes it, monocular,
    with the focal length times `focal_scale`, the run's focal check) against the
    sequence's depth images."""
    import dataclasses

    from eprecon.data.readers import open_sequence
    from eprecon.eval.depth import DepthAccumulator
    from eprecon.geometry.selfcal import scaled_focal
    from eprecon.inference import (
        InferenceConfig,
        keyframe_windows,
        views_of_reader,
        with_plane_sweep_depth,
    )

    config = InferenceConfig()
    views = [dataclasses.replace(v, intrinsics=scaled_focal(v.intrinsics, focal_scale))
             for v in views_of_reader(open_sequence(scene_dir, load_depth=False))]
    windows = with_plane_sweep_depth(views, keyframe_windows(views, config), config.mvs)
    truth = {f.index: f.depth_m for f in open_sequence(scene_dir, load_depth=True)}
    acc = DepthAccumulator()
    import cv2

    for window in windows:
        for view in window:
            gt = truth.get(view.index)
            if gt is None or view.depth_m is None:
                continue
            pred = np.asarray(view.depth_m, dtype=np.float32)
            if pred.shape != gt.shape:
                pred = cv2.resize(pred, (gt.shape[1], gt.shape[0]),
                                  interpolation=cv2.INTER_NEAREST)
            acc.add(pred, gt)
    return acc.result()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--out", type=Path, default=Path("out/real"))
    parser.add_argument("--threads", default="2")
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args(argv)

    from eprecon.data.readers import open_sequence
    from eprecon.geometry.ply import read_ply
    from pipeline.cli import main as cli

    data = args.data
    nested = [p for p in sorted(data.iterdir()) if (p / "color").is_dir()]
    scene = nested[0] if nested else data
    given = data / "gt_points.npz"
    common = ["--threads", args.threads] + (["--checkpoint", args.checkpoint]
                                            if args.checkpoint else [])
    inputs = {"folder": [str(scene)]}
    if (data / "video.mp4").is_file() and (data / "poses.txt").is_file():
        inputs["video"] = [str(data / "video.mp4"), "--poses", str(data / "poses.txt"),
                           "--intrinsics", str(data / "intrinsics.txt")]
    rows = {}
    for name, source in inputs.items():
        out = args.out / name
        t0 = time.perf_counter()
        code = cli(["run", *source, "--out", str(out), "--no-rrd", *common])
        if code != 0:
            raise SystemExit(f"eprecon run {name} exited {code}")
        mesh = read_ply(out / "mesh.ply")
        summary = json.loads((out / "summary.json").read_text())
        poses = run_poses(out)
        frames = [SimpleNamespace(intrinsics=f.intrinsics, world_from_cam=poses[f.index])
                  for f in open_sequence(scene, load_depth=False) if f.index in poses]
        gt_points = (np.load(given)["points"] if given.is_file()
                     else reference_points(scene, poses))
        rows[name] = {**score_mesh(mesh, gt_points, frames),
                      # The floor at z = 0 only where the run's world has +z up.
                      "floor_share": (floor_share(mesh) if "+z" in summary["pose"]["up_from"]
                                      else float("nan")),
                      "keyframes_per_s": summary["keyframes_per_s"],
                      "up_from": summary["pose"]["up_from"],
                      "focal_scale": (summary.get("focal_check") or {}).get("focal_scale", 1.0),
                      "run_s": round(time.perf_counter() - t0, 1)}
    depth = keyframe_depth(scene, rows["folder"]["focal_scale"])

    print(f"{'input':<8} {'F':>6} {'Prec':>6} {'Rec':>6} {'Acc cm':>7} {'Comp cm':>8} "
          f"{'floor':>6} {'kf/s':>5} {'focal':>6}  up")
    for name, r in rows.items():
        print(f"{name:<8} {r['fscore']:6.3f} {r['precision']:6.3f} {r['recall']:6.3f} "
              f"{r['acc_cm']:7.2f} {r['comp_cm']:8.2f} {r['floor_share']:6.3f} "
              f"{r['keyframes_per_s']:5.2f} {r['focal_scale']:6.3f}  {r['up_from']}")
    print(f"keyframe depth (plane sweep vs depth images): abs rel {depth['abs_rel']:.3f}, "
          f"delta<1.25 {depth['delta_1_25']:.3f}, covers {depth['depth_complete']:.3f} of "
          f"the depth pixels")
    (args.out / "real_sequence.json").write_text(json.dumps(
        {"runs": rows, "keyframe_depth": depth}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
