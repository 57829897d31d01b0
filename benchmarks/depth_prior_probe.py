"""How well the variance of multi-view features separates surface from free space: the
depth prior's premise (EPRecon eq. 1-2), measured for several feature sources.

For each fragment (9 keyframes) of the given rooms, every voxel of an 8 cm grid over the
fragment volume (the depth prior's grid) is projected into the views that see it within
3 m; features are sampled there and their mean and variance over those views taken. A
voxel is *surface* when, in most views that see it unoccluded, it lies within 8 cm of the
depth image's surface, and *free* when every such view sees it at least 16 cm in front of
the surface (voxels behind surfaces, or seen by fewer than 2 views, are left out). Per
feature source it prints two AUCs of surface against free voxels:

- `variance`: the score -mean_c(var_c / mean var_c), no learning (low variance: surface);
- `probe`: a logistic regression on the standardised variances, trained on the voxels of
  every room but the last and scored on the last room's (rooms are never mixed).

Feature sources: `rgb` (the images at 320 x 240), `lite0_s4` / `lite0_s8` (ImageNet
EfficientNet-Lite0 blocks at strides 4 and 8, `eprecon.model.efficientnet`), and
`shipped_s4` / `shipped_s8` (the shipped network's FPN at strides 4 and 8).

    python benchmarks/depth_prior_probe.py data/probe/scene000{0,1,2}_00 [--fragments 6]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

IMAGE_HW = (240, 320)
VOXEL_M = 0.08
DIMS = (48, 48, 48)
MAX_DEPTH_M = 3.0
SURFACE_M = 0.08
FREE_M = 0.16


def auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tied ranks averaged)."""
    from scipy.stats import rankdata

    pos = np.asarray(positive, bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def voxel_labels(centres: torch.Tensor, poses: torch.Tensor, k_full: torch.Tensor,
                 depths: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """(N,) int8 labels (1 surface, 0 free, -1 left out) and (V, N) bool visibility of
    voxel centres ((N, 3) metres) in views with depth images (metres, full resolution)."""
    from eprecon.model.projection import project_to_views

    h, w = depths[0].shape
    proj = project_to_views(centres, poses, k_full, (h, w), 1, MAX_DEPTH_M)
    v_count, n = proj.valid.shape
    surface = torch.zeros(v_count, n, dtype=torch.bool)
    free = torch.zeros(v_count, n, dtype=torch.bool)
    for v in range(v_count):
        ok = proj.valid[v]
        uv = proj.uv[v].round().long()
        u = uv[:, 0].clamp(0, w - 1)
        r = uv[:, 1].clamp(0, h - 1)
        d_img = torch.from_numpy(np.asarray(depths[v], np.float32))[r, u]
        ok = ok & (d_img > 0)
        gap = d_img - proj.depth[v]
        surface[v] = ok & (gap.abs() < SURFACE_M)
        free[v] = ok & (gap > FREE_M)
    informative = surface | free
    n_inf = informative.sum(0)
    n_surface = surface.sum(0)
    labels = torch.full((n,), -1, dtype=torch.int8)
    labels[(n_inf >= 1) & (n_surface * 2 > n_inf)] = 1
    labels[(n_inf >= 1) & (n_surface == 0)] = 0
    return labels, proj.valid


def fit_probe(train_x: np.ndarray, train_y: np.ndarray):
    """A class-balanced, lightly regularised logistic regression on standardised log
    variances ((N, C) -> (N,) labels 0 / 1); returns the scoring function."""
    logs = np.log(train_x + 1e-12)
    mu, sd = logs.mean(0), logs.std(0) + 1e-6
    xt = torch.from_numpy((logs - mu) / sd)
    yt = torch.from_numpy(train_y.astype(np.float64))
    w = torch.zeros(xt.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=200)
    pos_weight = torch.tensor(float((1 - yt).sum() / yt.sum().clamp_min(1)))

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(xt @ w + b, yt, pos_weight=pos_weight)
        loss = loss + 1e-3 * w.square().sum()
        loss.backward()
        return loss

    opt.step(closure)

    def score(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return (torch.from_numpy((np.log(x + 1e-12) - mu) / sd) @ w + b).numpy()

    return score


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", type=Path, nargs="+")
    parser.add_argument("--fragments", type=int, default=6, help="per room")
    parser.add_argument("--checkpoint", default="weights/eprecon_cpu.safetensors")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("out/depth_prior_probe.json"))
    args = parser.parse_args(argv)
    if len(args.scenes) < 2:
        parser.error("give at least two rooms (the probe is scored on the last)")
    torch.set_num_threads(args.threads)

    from eprecon.data.readers import open_sequence
    from eprecon.geometry.volume import fragment_volume
    from eprecon.inference import InferenceConfig, keyframe_windows, load_model, views_of_reader
    from eprecon.model.backbone import EfficientLiteFPN, load_pretrained_encoder
    from eprecon.model.efficientnet import normalize_imagenet
    from eprecon.model.projection import masked_mean_var, project_to_views, sample_features

    lite = EfficientLiteFPN().eval()
    load_pretrained_encoder(lite)
    shipped = load_model(args.checkpoint).backbone.eval()

    def sources(images: torch.Tensor) -> dict[str, tuple[torch.Tensor, int]]:
        with torch.no_grad():
            l4, l8 = lite.encoder.features(normalize_imagenet(images), (4, 8))
            s4, s8, _ = shipped(images)
        return {"rgb": (images, 1), "lite0_s4": (l4, 4), "lite0_s8": (l8, 8),
                "shipped_s4": (s4, 4), "shipped_s8": (s8, 8)}

    per_room: list[dict[str, tuple[np.ndarray, np.ndarray]]] = []
    for scene in args.scenes:
        views = views_of_reader(open_sequence(scene, load_depth=True))
        windows = keyframe_windows(views, InferenceConfig())[: args.fragments]
        room: dict[str, list] = {}
        for window in windows:
            poses = torch.from_numpy(np.stack([v.world_from_cam for v in window]))
            k0 = window[0].intrinsics
            k_full = torch.stack([v.intrinsics.matrix(torch.float64) for v in window])
            grid = fragment_volume(poses, k_full, (k0.height, k0.width), MAX_DEPTH_M, VOXEL_M,
                                   DIMS, 4, -0.2)
            centres = grid.centers(grid.all_indices()).to(torch.float64)
            labels, _ = voxel_labels(centres, poses, k_full, [v.depth_m for v in window])
            keep = labels >= 0
            centres, labels = centres[keep], labels[keep]
            images = torch.stack([torch.from_numpy(np.ascontiguousarray(v.image)).permute(2, 0, 1)
                                  for v in window]).float() / 255.0
            images = F.interpolate(images, size=IMAGE_HW, mode="bilinear", align_corners=False)
            scale = IMAGE_HW[1] / k0.width
            k_model = k_full.clone()
            k_model[:, :2] *= scale
            k_model[:, 0, 2] = (k_full[:, 0, 2] + 0.5) * scale - 0.5
            k_model[:, 1, 2] = (k_full[:, 1, 2] + 0.5) * scale - 0.5
            for name, (feats, stride) in sources(images).items():
                proj = project_to_views(centres, poses, k_model, tuple(feats.shape[-2:]),
                                        stride, MAX_DEPTH_M)
                vals = sample_features(feats.double(), proj.grid)
                _, var, count = masked_mean_var(vals, proj.valid)
                two = count >= 2
                room.setdefault(name, []).append((var[two].numpy(), labels[two].numpy()))
        per_room.append({n: (np.concatenate([a for a, _ in parts]),
                             np.concatenate([b for _, b in parts])) for n, parts in room.items()})

    results = {}
    for name in per_room[0]:
        train_x = np.concatenate([r[name][0] for r in per_room[:-1]])
        train_y = np.concatenate([r[name][1] for r in per_room[:-1]])
        test_x, test_y = per_room[-1][name]
        scale = train_x.mean(0) + 1e-12
        unsupervised = auc(-(test_x / scale).mean(1), test_y == 1)
        score = fit_probe(train_x, train_y)(test_x)
        results[name] = {"variance_auc": unsupervised, "probe_auc": auc(score, test_y == 1),
                         "surface": int((test_y == 1).sum()), "free": int((test_y == 0).sum())}
    print(f"{'features':<11} {'variance AUC':>12} {'probe AUC':>10} {'surface':>8} {'free':>8}")
    for name, r in results.items():
        print(f"{name:<11} {r['variance_auc']:12.3f} {r['probe_auc']:10.3f} {r['surface']:8d} "
              f"{r['free']:8d}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
