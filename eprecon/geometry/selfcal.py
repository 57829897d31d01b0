"""The focal length from the video itself: the scale of the intrinsics under which the
plane sweep between neighbouring frames is most photo-consistent.

With metric poses, a wrong focal length does not only rescale the depth a sweep finds:
the image motion a rotation causes depends on it too, so under a wrong focal length no
depth makes a handheld camera's frames agree, and the sweep's best matching cost rises.
Measured on the shared real kitchen (its given colour focal length of 585 px belongs to
the depth camera), 2026-12-23: the mean best cost over 15 keyframes is 0.227 at 585 px and
lowest, 0.186, at 525 px; there the swept depth loses its bias (median ratio to the
sensor's depth 1.16 -> 0.99, abs rel 0.44 -> 0.23).

    est = estimate_focal_scale(images, intrinsics, world_from_cam, refs, MvsConfig())
    k = scaled_focal(k, est.scale)         # fx, fy times est.scale

The principal point is kept: it is rarely far off, and with a fronto-parallel sweep it
trades against rotation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from eprecon.geometry.mvs import MvsConfig, grey, pick_sources, plane_sweep_depth


@dataclass(frozen=True)
class FocalSearch:
    """How the focal scale is searched.

    Attributes:
        coarse_step: the first pass tries 1 +- coarse_step, then walks on in these steps
            towards the lower cost while it falls, up to `max_change`.
        fine_step: the second pass tries the coarse best +- fine_step; a parabola through
            the best three costs gives the estimate.
        max_change: the largest relative change considered (0.2: 0.8x to 1.2x).
        max_refs: reference frames used (spread over the ones given).
        min_gain: the estimate is used only if its cost is at least this fraction below
            the cost at scale 1 (else the given focal length stands): a flat cost curve
            (a camera that only translates) says nothing about the focal length.
    """

    coarse_step: float = 0.05
    fine_step: float = 0.0125
    max_change: float = 0.2
    max_refs: int = 6
    min_gain: float = 0.03

    def __post_init__(self) -> None:
        if not 0 < self.fine_step < self.coarse_step <= self.max_change < 1:
            raise ValueError("need 0 < fine_step < coarse_step <= max_change < 1")
        if self.max_refs < 1 or not 0 <= self.min_gain < 1:
            raise ValueError("need max_refs >= 1 and 0 <= min_gain < 1")


@dataclass(frozen=True)
class FocalEstimate:
    """The result: `scale` (1.0 when not changed), `used` (whether it differs from the
    given focal length), the cost at scale 1 and at the estimate, every (scale, cost)
    tried, and the reference frames that had sources."""

    scale: float
    used: bool
    cost_given: float
    cost_best: float
    tried: tuple[tuple[float, float], ...]
    refs: tuple[int, ...]


def scaled_focal(k, scale: float):
    """`Intrinsics` `k` with fx and fy times `scale` (principal point and size kept)."""
    return dataclasses.replace(k, fx=k.fx * scale, fy=k.fy * scale)


def sweep_cost(greys: Sequence[torch.Tensor], intrinsics: Sequence, world_from_cam: np.ndarray,
               refs: Sequence[int], sources: Sequence[Sequence[int]], scale: float,
               config: MvsConfig, pool: Executor | None = None) -> float:
    """Mean best plane-sweep cost (1 - ZNCC) over the pixels some source sees, averaged
    over `refs`, with every focal length times `scale`.

    Args:
        greys: (h, w) grey images at `config.size` of the sequence's frames.
        intrinsics: their `Intrinsics` (full resolution).
        world_from_cam: (N, 4, 4) float poses, metres.
        refs, sources: reference frames and each one's source frames.
        pool: sweeps the references at once on its workers (None: one after another);
            the cost is the same either way.
    """
    h, w = config.size
    poses = torch.from_numpy(np.asarray(world_from_cam, np.float64))

    def ref_cost(ref: int, src: Sequence[int]) -> float | None:
        k_ref = scaled_focal(intrinsics[ref], scale).resized(w, h).matrix(torch.float32)
        k_src = torch.stack([scaled_focal(intrinsics[j], scale).resized(w, h).matrix(torch.float32)
                             for j in src])
        _, cost = plane_sweep_depth(greys[ref], torch.stack([greys[j] for j in src]), k_ref,
                                    k_src, poses[ref], poses[list(src)], config)
        seen = cost < 2.0
        return float(cost[seen].mean()) if seen.any() else None

    got = pool.map(ref_cost, refs, sources) if pool is not None else map(ref_cost, refs, sources)
    costs = [c for c in got if c is not None]
    return float(np.mean(costs)) if costs else float("nan")


def _one_torch_thread() -> None:
    torch.set_num_threads(1)  # per thread: OpenMP's and MKL's counts are the caller's


def sweep_pool(workers: int) -> ThreadPoolExecutor | None:
    """Threads that sweep references at once, one torch thread each (None for 1).

    A sweep's operations are too small for torch to split well: measured 2026-12-25 (AMD
    EPYC, 2 cores, the shared real kitchen's focal check, 54 sweeps at 90 x 120): 1.65 s
    one after another at 1 torch thread, 1.21 s at 2, 0.93-0.96 s on two such threads.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return None if workers == 1 else ThreadPoolExecutor(workers, initializer=_one_torch_thread)


def estimate_focal_scale(images: Sequence[np.ndarray], intrinsics: Sequence,
                         world_from_cam: np.ndarray, refs: Sequence[int],
                         config: MvsConfig | None = None,
                         search: FocalSearch | None = None, workers: int = 1
                         ) -> FocalEstimate:
    """The focal-length scale that makes the sweep most photo-consistent (module
    docstring); 1.0 (unused) when no reference frame has sources or the gain is small.

    Args:
        images: the sequence's (H, W, 3) uint8 RGB images (only refs and sources read).
        intrinsics: their `Intrinsics`.
        world_from_cam: (N, 4, 4) float metric poses.
        refs: candidate reference frames (e.g. the keyframes so far).
        config: the sweep's settings (default `MvsConfig()`); search: `FocalSearch()`.
        workers: references swept at once (`sweep_pool`); the estimate is the same.
    """
    pool = sweep_pool(workers)
    try:
        return _estimate(images, intrinsics, world_from_cam, refs, config, search, pool)
    finally:
        if pool is not None:
            pool.shutdown()


def _estimate(images: Sequence[np.ndarray], intrinsics: Sequence, world_from_cam: np.ndarray,
              refs: Sequence[int], config: MvsConfig | None, search: FocalSearch | None,
              pool: Executor | None) -> FocalEstimate:
    config = config or MvsConfig()
    search = search or FocalSearch()
    poses = np.asarray(world_from_cam, np.float64)
    with_src = [(r, pick_sources(poses, r, config)) for r in refs]
    with_src = [(r, s) for r, s in with_src if s]
    if len(with_src) > search.max_refs:
        pick = np.linspace(0, len(with_src) - 1, search.max_refs).round().astype(int)
        with_src = [with_src[i] for i in pick]
    if not with_src:
        return FocalEstimate(1.0, False, float("nan"), float("nan"), (), ())
    need = sorted({r for r, _ in with_src} | {j for _, s in with_src for j in s})
    greys = {i: grey(images[i], config.size) for i in need}
    g = [greys.get(i) for i in range(len(poses))]
    rs = [r for r, _ in with_src]
    ss = [s for _, s in with_src]
    tried: dict[float, float] = {}

    def cost(scale: float) -> float:
        key = round(scale, 6)
        if key not in tried:
            tried[key] = sweep_cost(g, intrinsics, poses, rs, ss, key, config, pool)
        return tried[key]

    # The given focal length first, with its coarse neighbours. The cost curve is smooth
    # in the scale with one minimum (on the sequences measured), and a focal length 10 %
    # off already gains > 10 % one coarse step towards the truth; where neither neighbour
    # gains half of `min_gain`, the given one stands. Most inputs stop here.
    step = search.coarse_step
    given_cost = cost(1.0)
    if min(cost(1.0 - step), cost(1.0 + step)) > given_cost * (1.0 - search.min_gain / 2):
        return FocalEstimate(1.0, False, given_cost, given_cost, tuple(sorted(tried.items())),
                             tuple(rs))
    # Downhill from the better neighbour in coarse steps while the cost falls: with one
    # minimum, where the walk stops is the coarse grid's best, found with 5 sweeps of
    # the references instead of all 9 (a focal length 11 % off: 9 of 13 in all).
    n = round(search.max_change / step)
    sign = -1 if cost(1.0 - step) < cost(1.0 + step) else 1
    k = 1
    while k < n and cost(1.0 + sign * (k + 1) * step) < cost(1.0 + sign * k * step):
        k += 1
    best = min(tried, key=tried.get)
    for d in (-2, -1, 1, 2):
        cost(best + d * search.fine_step)
    best = min(tried, key=tried.get)
    # A parabola through the best and its two nearest tried neighbours.
    scales = sorted(tried)
    i = scales.index(best)
    estimate = best
    if 0 < i < len(scales) - 1:
        x0, x1, x2 = scales[i - 1], best, scales[i + 1]
        y0, y1, y2 = tried[x0], tried[x1], tried[x2]
        denom = (x0 - x1) * (x0 - x2) * (x1 - x2)
        a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / denom
        b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / denom
        if a > 0:
            estimate = float(np.clip(-b / (2 * a), x0, x2))
    given = cost(1.0)
    best_cost = min(tried.values())
    used = bool(np.isfinite(given) and best_cost <= given * (1.0 - search.min_gain)
                and abs(estimate - 1.0) > search.fine_step / 2)
    return FocalEstimate(estimate if used else 1.0, used, given, best_cost,
                         tuple(sorted(tried.items())), tuple(rs))
