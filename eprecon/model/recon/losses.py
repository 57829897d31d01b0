"""The reconstruction's training losses: occupancy BCE and log-L1 TSDF per level."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

from eprecon.model.types import LevelTargets, ReconOutput


def _signed_log(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def recon_losses(output: ReconOutput, targets: list[LevelTargets],
                 pos_weight: float | None = None, *, pos_weight_scale: float = 1.5,
                 pos_weight_range: tuple[float, float] = (1.0, 5.0),
                 bands: tuple[float, ...] | None = None,
                 unobserved_as_empty: bool = False) -> dict[str, Tensor]:
    """Occupancy BCE and log-L1 TSDF losses per level (EPRecon eq. 5-6), over the voxels
    each level worked on whose ground truth is observed.

    Args:
        output: the reconstruction of a fragment, coarse first.
        targets: one `LevelTargets` per level, dense over that level's grid.
        pos_weight: BCE weight of occupied voxels; None: per level and batch,
            `pos_weight_scale * negatives / positives` clamped to `pos_weight_range`
            (computed without gradient; the voxel sets are mostly near the surface, yet
            free space still outnumbers it). The upper clamp is kept low: a large weight
            makes an untrained net call everything occupied, and the next level's voxel
            count (and step time) explodes.
        bands: per level, |TSDF| below which the ground truth is occupied
            (`ReconConfig.bands`); None: 1.0.
        unobserved_as_empty: the occupancy BCE also covers the voxels whose ground truth
            is unobserved, as empty (`ReconConfig.unobserved_as_empty`); the positive
            weight then counts them among the negatives. The TSDF loss stays on the
            observed voxels.
    Returns:
        `occ_l{i}`, `tsdf_l{i}` per level and their sums `occ`, `tsdf`: () float tensors;
        0 (with a gradient path to the outputs) for levels without observed voxels.
    """
    if len(targets) != len(output.levels):
        raise ValueError(f"{len(output.levels)} levels but {len(targets)} targets")
    if bands is not None and len(bands) != len(targets):
        raise ValueError(f"{len(bands)} occupancy bands for {len(targets)} levels")
    losses: dict[str, Tensor] = {}
    occ_total: Tensor | None = None
    tsdf_total: Tensor | None = None
    for i, (lvl, tgt) in enumerate(zip(output.levels, targets)):
        if tuple(tgt.tsdf.shape) != lvl.grid.dims:
            raise ValueError(f"level {i}: targets of shape {tuple(tgt.tsdf.shape)} for a grid "
                             f"of {lvl.grid.dims}")
        logits, tsdf = lvl.occ_logits.float(), lvl.tsdf.float()
        # Zero that still depends on the outputs, so that backward always runs.
        zero = logits.sum() * 0.0 + tsdf.sum() * 0.0
        c = lvl.coords.to(tgt.tsdf.device)
        obs = tgt.observed[c[:, 0], c[:, 1], c[:, 2]].to(logits.device)
        if not bool(obs.any()):
            occ, tsd = zero, zero
        else:
            band = 1.0 if bands is None else bands[i]
            gt_occ = tgt.occupied_within(band)[c[:, 0], c[:, 1], c[:, 2]]
            gt_occ = gt_occ.to(logits.device)[obs].float()
            gt_tsdf = tgt.tsdf[c[:, 0], c[:, 1], c[:, 2]].to(logits.device)[obs].float()
            with torch.no_grad():
                if pos_weight is None:
                    pos = gt_occ.sum()
                    # The negatives the BCE sees: with unobserved voxels as empty, those
                    # too (counting only the observed ones under-weighted the occupied
                    # voxels, and trained nets ended conservative: val recall 0.05).
                    seen = logits.numel() if unobserved_as_empty else gt_occ.numel()
                    w = (pos_weight_scale * (seen - pos) / pos.clamp_min(1.0))
                    w = w.clamp(*pos_weight_range).reshape(1)
                else:
                    w = torch.tensor([float(pos_weight)], device=logits.device)
            if unobserved_as_empty:
                full = torch.zeros_like(logits)
                full[obs] = gt_occ
                occ = F.binary_cross_entropy_with_logits(logits, full, pos_weight=w)
            else:
                occ = F.binary_cross_entropy_with_logits(logits[obs], gt_occ, pos_weight=w)
            tsd = (_signed_log(tsdf[obs]) - _signed_log(gt_tsdf.clamp(-1.0, 1.0))).abs().mean()
        losses[f"occ_l{i}"] = occ
        losses[f"tsdf_l{i}"] = tsd
        occ_total = occ if occ_total is None else occ_total + occ
        tsdf_total = tsd if tsdf_total is None else tsdf_total + tsd
    assert occ_total is not None and tsdf_total is not None
    losses["occ"] = occ_total
    losses["tsdf"] = tsdf_total
    return losses
