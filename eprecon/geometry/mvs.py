"""Depth of a keyframe from its neighbouring video frames: a plane sweep with ZNCC.

Beyond the paper. The network's depth cues are learnt from 33 generated rooms and do not
generalise (measured 2026-12-17: log-depth L1 0.22-0.25 on held-out rooms, a constant
2 m scoring 0.25), while the reconstruction, handed a good depth map, reaches F 0.75
(with the rooms' depth images). The frames between keyframes are a stereo rig that is already
there: the keyframes pan ~15 degrees apart, but neighbouring frames overlap almost
entirely with a baseline of several centimetres. Measured on the two validation rooms
(60 x 80, 48 planes, two frames either side, 2026-12-17): 88-92 % of the pixels get a
depth, and of those 95-96 % are within 25 % (median error 2 %; the learnt head: 69 %
within 25 %). Frames on both sides matter: with past frames only, the image's leading
edge (where new content enters a panning view) has no match (log-depth L1 0.35 against
0.11 before filtering). One source a side: 94 % within 25 %.

A classical cost volume, written here because no dependency has one for posed frames on
CPU (OpenCV's stereo matchers need rectified pairs; COLMAP's patch-match stereo needs
CUDA):

    depth_m, cost = plane_sweep_depth(ref, sources, k_ref, k_sources,
                                      world_from_ref, world_from_sources, MvsConfig())

and `pick_sources` chooses the neighbours by baseline, so that the same settings work at
any frame rate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

# Planes swept at once (`PlaneSweep.add`): a chunk's maps stay in cache where the whole
# volume's do not. Measured 2026-12-25 (AMD EPYC with AVX-512, 90 x 120, 48 planes, four
# sources, one keyframe, best of 8): 52-62 ms at 1 thread with chunks of 4 or 8 planes,
# 79 with 16, 105 with all 48 at once.
_PLANE_CHUNK = 8


@dataclass(frozen=True)
class MvsConfig:
    """Settings of the plane sweep.

    Attributes:
        size: (h, w) pixels the depth map is computed at (the images are resized to
            it), each >= 8. Measured 2026-12-23 (keyframes of two photometric generated
            rooms and ICL-NUIM living room 1; 2 threads, AMD EPYC): at 90 x 120 with
            `aggregate_radius` 3 against 60 x 80 with 2, abs rel 0.072 / 0.112 / 0.078 ->
            0.047 / 0.071 / 0.059 and delta < 1.25 0.938 / 0.878 / 0.920 -> 0.961 / 0.928 /
            0.940, at 45 against 20 ms a keyframe; 120 x 160 gains another point of
            delta at 80 ms.
        min_depth_m, max_depth_m: the swept depth range; planes are uniform in inverse
            depth (equal steps in disparity).
        num_planes: depth hypotheses (a plane step is ~7 % of depth at 2 m with 48
            planes from 0.3 to 8 m, and the parabola refines within it: median error 2 %
            on validation rooms, as with 64 planes; 32 planes lose 1-3 points).
        ncc_radius: half-size of the ZNCC window, pixels at `size`.
        aggregate_radius: half-size of the box filter on the cost volume (0: none).
        max_cost: pixels whose best cost (1 - ZNCC, 0..2) is above this get depth 0
            (unknown): textureless or occluded, where a wrong depth does more harm than
            none.
        min_baseline_m, max_baseline_m, max_rotation_deg: which neighbouring frames may
            serve as sources (`pick_sources`): camera centres between these many metres
            from the keyframe's, turned by at most this many degrees from it.
        target_baseline_m: sources at least this far from the keyframe are preferred;
            shorter ones (down to `min_baseline_m`) fill in where the walk gives too
            few. Real poses carry errors, and a pose error costs depth in proportion to
            1 / baseline: the shared real kitchen's KinectFusion poses leave a median
            epipolar error of 1.5 px on matched corners, against 0.3 px on generated
            walks. Measured 2026-12-23 (3 generated rooms of the `train` preset, seed 4,
            2 photometric ones and ICL-NUIM, with 0.1 deg / 3 mm of pose noise per frame,
            which gives the kitchen's epipolar error): preferring 8 cm, up to 0.6 m and
            35 deg, against the nearest frames of 4-40 cm and 25 deg, delta < 1.25 0.887
            -> 0.897 and 0.891 -> 0.912 with the noise, 0.949 and 0.943 -> 0.942 without,
            at the same cost and coverage; requiring 8 cm (no fallback) lost 2 points of
            coverage where the camera pans more than it moves.
        sources_per_side: up to this many source frames before and after the keyframe.
        max_frame_gap: neighbours are searched this many frames away at most (frames of
            the sequence, not keyframes).
    """

    size: tuple[int, int] = (90, 120)
    min_depth_m: float = 0.3
    max_depth_m: float = 8.0
    num_planes: int = 48
    ncc_radius: int = 2
    aggregate_radius: int = 3
    max_cost: float = 0.5
    min_baseline_m: float = 0.04
    target_baseline_m: float = 0.08
    max_baseline_m: float = 0.6
    max_rotation_deg: float = 35.0
    sources_per_side: int = 2
    max_frame_gap: int = 30

    def __post_init__(self) -> None:
        if len(self.size) != 2 or min(self.size) < 8:
            raise ValueError(f"MvsConfig.size must be (h, w) of at least 8, got {self.size}")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ValueError(f"need 0 < min_depth_m < max_depth_m, got {self.min_depth_m}, "
                             f"{self.max_depth_m}")
        if self.num_planes < 2 or self.ncc_radius < 1 or self.aggregate_radius < 0:
            raise ValueError("need num_planes >= 2, ncc_radius >= 1, aggregate_radius >= 0")
        if not 0 <= self.min_baseline_m <= self.target_baseline_m <= self.max_baseline_m \
                or self.min_baseline_m == self.max_baseline_m:
            raise ValueError(f"need 0 <= min_baseline_m <= target_baseline_m <= "
                             f"max_baseline_m and min < max, got {self.min_baseline_m}, "
                             f"{self.target_baseline_m}, {self.max_baseline_m}")
        if self.sources_per_side < 1 or self.max_frame_gap < 1 or not self.max_cost > 0:
            raise ValueError("need sources_per_side >= 1, max_frame_gap >= 1, max_cost > 0")


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    r = a[:3, :3].T @ b[:3, :3]
    return math.degrees(math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def _check_poses(world_from_cam: np.ndarray, ref: int) -> np.ndarray:
    poses = np.asarray(world_from_cam, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cam must be (N, 4, 4), got {poses.shape}")
    if not 0 <= ref < len(poses):
        raise ValueError(f"ref {ref} is not a frame of {len(poses)}")
    return poses


def _side(poses: np.ndarray, ref: int, step: int, config: MvsConfig
          ) -> tuple[list[int], list[int], bool]:
    """The source candidates on one side of `ref` (step -1: before, +1: after): those at
    least `target_baseline_m` away (nearest first, at most `sources_per_side`), the
    shorter ones (longest first), and whether more frames on that side could still
    change them (False: decided)."""
    far: list[int] = []  # baseline >= target_baseline_m, nearest first
    near: list[int] = []  # min_baseline_m <= baseline < target_baseline_m
    j = ref + step
    pending = False
    while len(far) < config.sources_per_side:
        if abs(j - ref) > config.max_frame_gap:
            break
        if not 0 <= j < len(poses):
            pending = True
            break
        base = float(np.linalg.norm(poses[j, :3, 3] - poses[ref, :3, 3]))
        if base > config.max_baseline_m or \
                _rotation_deg(poses[ref], poses[j]) > config.max_rotation_deg:
            break
        if base >= config.target_baseline_m:
            far.append(j)
        elif base >= config.min_baseline_m:
            near.append(j)
        j += step
    # Short baselines only where the long ones run out, the longest of them first.
    near.sort(key=lambda i: -float(np.linalg.norm(poses[i, :3, 3] - poses[ref, :3, 3])))
    return far, near, pending


def _chosen(far: list[int], near: list[int], config: MvsConfig) -> list[int]:
    return (far + near)[:config.sources_per_side]


def pick_sources(world_from_cam: np.ndarray, ref: int, config: MvsConfig = MvsConfig()
                 ) -> list[int]:
    """Indices of the frames that serve as the plane sweep's sources for frame `ref`.

    On each side of `ref`, the frames (at most `max_frame_gap` away, the search stopping
    at the first frame beyond `max_baseline_m` or `max_rotation_deg`) whose baseline to
    `ref` is at least `target_baseline_m`, nearest first, up to `sources_per_side`; where
    there are fewer, the longest of those between `min_baseline_m` and the target fill
    in. Too short a baseline gives little depth resolution and turns small pose errors
    into large depth errors, too long a one (or too much rotation) little overlap.

    Args:
        world_from_cam: (N, 4, 4) float poses of the sequence's frames, in order, metres.
        ref: index of the reference frame in it.
    Returns:
        source indices, those before `ref` first (possibly empty).
    """
    poses = _check_poses(world_from_cam, ref)
    before = _chosen(*_side(poses, ref, -1, config)[:2], config)
    after = _chosen(*_side(poses, ref, 1, config)[:2], config)
    return sorted(before) + after


def decided_sources(world_from_cam: np.ndarray, ref: int, config: MvsConfig = MvsConfig()
                    ) -> tuple[list[int], bool]:
    """The sources of `ref` that frames after the last of `world_from_cam` can no longer
    change, and whether such frames could still add to them.

    The list is a prefix of what `pick_sources` gives on any longer stream (all of it
    when nothing is pending): a stream sweeps `ref` against each of these as it
    arrives (`PlaneSweep.add`, in this order) and finishes the sweep once nothing is
    pending, or at the end of the stream with `pick_sources` of what it has.

    Args:
        world_from_cam: (N, 4, 4) float poses of the frames so far, in order, metres.
        ref: index of the reference frame in it.
    Returns:
        (source indices in `pick_sources`' order, pending).
    """
    poses = _check_poses(world_from_cam, ref)
    before = sorted(_chosen(*_side(poses, ref, -1, config)[:2], config))
    far, near, pending = _side(poses, ref, 1, config)
    # While pending, a later frame may still be a long baseline and displace the short
    # ones; the long ones found so far stay, first.
    return before + (far if pending else _chosen(far, near, config)), pending


def _stacked_window_sum(stacked: Tensor, r: int) -> Tensor:
    """Sums over (2r+1)^2 windows of images stacked in rows with r zero rows between
    them: `stacked` (..., h + 2r, w) float32 whose first and last r rows are 0; the same
    shape out, each image's rows the sums over its own pixels, zero outside (the gap
    rows' own sums are not meaningful).

    OpenCV's box filter over the whole stack at once, as one tall image: the zero rows
    keep the images apart. Measured 2026-12-25 (AMD EPYC, 1 thread, 24 maps of
    90 x 120): 240 us, against 570 us for torch's shifted adds of a padded tensor
    (torch has no box filter of its own on CPU; avg_pool2d was ~5x slower still).
    """
    import cv2  # imported where used: `pipeline.run` imports this module at its top

    if stacked.dtype != torch.float32 or not stacked.is_contiguous():
        raise ValueError("stacked images must be contiguous float32")
    k = 2 * r + 1
    flat = stacked.numpy().reshape(-1, stacked.shape[-1])
    out = cv2.boxFilter(flat, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return torch.from_numpy(out).reshape(stacked.shape)


def _with_gaps(x: Tensor, r: int) -> Tensor:
    """(..., h, w) -> (..., h + 2r, w): r zero rows above and below each image."""
    return F.pad(x, (0, 0, r, r)).contiguous()


def _window_sum(x: Tensor, r: int) -> Tensor:
    """Sum over a (2r+1)^2 window, zero outside the image, of (..., h, w) float32."""
    return _stacked_window_sum(_with_gaps(x.float(), r), r)[..., r:r + x.shape[-2], :]


def _window_count(shape: tuple[int, int], r: int) -> Tensor:
    """(h, w) float32: how many pixels of the image each clipped window holds."""
    return _window_sum(torch.ones(shape), r)


class PlaneSweep:
    """A fronto-parallel plane sweep of one reference view, its sources added one at a
    time (`add`), so that a stream sweeps a keyframe against each neighbour as that
    neighbour arrives and only the last step (`result`) waits for the last source.

    Each plane's depth warps a source onto the reference; the cost is 1 - ZNCC over a
    (2r+1)^2 window, averaged over the sources that see the pixel, box-filtered, and the
    best plane wins (refined to sub-plane precision by a parabola through its
    neighbours' costs). Sources added in the same order give bit-identical results
    whether added at once or over time.

    Args:
        ref: (h, w) float grey image in [0, 1] at `config.size`.
        k_ref: (3, 3) float intrinsics of the reference at that size, pixels.
        world_from_ref: (4, 4) float pose, metres, OpenCV camera axes.
    """

    def __init__(self, ref: Tensor, k_ref: Tensor, world_from_ref: Tensor,
                 config: MvsConfig = MvsConfig()) -> None:
        if ref.dim() != 2:
            raise ValueError(f"ref must be (h, w), got {tuple(ref.shape)}")
        if tuple(k_ref.shape) != (3, 3):
            raise ValueError(f"k_ref must be (3, 3), got {tuple(k_ref.shape)}")
        if tuple(world_from_ref.shape) != (4, 4):
            raise ValueError(f"world_from_ref must be (4, 4), got {tuple(world_from_ref.shape)}")
        dt = torch.float32
        self.config = config
        self.sources = 0
        h, w = ref.shape
        r = config.ncc_radius
        # Per plane the warped source is laid out with r zero rows above and below
        # (h + 2r rows), so that the window sums of every plane of a chunk are one box
        # filter call (`_stacked_window_sum`); those rows are projected too and dropped.
        v, u = torch.meshgrid(torch.arange(-r, h + r, dtype=dt), torch.arange(w, dtype=dt),
                              indexing="ij")
        pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)  # (P, 3)
        self._rays = pix @ torch.linalg.inv(k_ref.to(dt)).T  # (P, 3), z = 1
        self._world_from_ref = world_from_ref.to(torch.float64)
        a = ref.to(dt)
        self._a_gaps = _with_gaps(a, r)  # (h + 2r, w)
        inv_count = 1.0 / _window_count((h, w), r)
        mu_a = _window_sum(a, r) * inv_count
        inv_sd_a = (_window_sum(a * a, r) * inv_count - mu_a * mu_a).clamp_min(1e-6).rsqrt()
        # (h + 2r, w), any finite value in the gap rows.
        self._inv_count = F.pad(inv_count, (0, 0, r, r), value=1.0)
        self._mu_a = F.pad(mu_a, (0, 0, r, r))
        self._inv_sd_a = F.pad(inv_sd_a, (0, 0, r, r), value=1.0)
        n = config.num_planes
        self._inv_lo, self._inv_hi = 1.0 / config.max_depth_m, 1.0 / config.min_depth_m
        self._planes = torch.linspace(self._inv_hi, self._inv_lo, n, dtype=dt)  # inverse depths
        self._depth = (1.0 / self._planes)[:, None]  # (D, 1): every pixel's hypotheses
        self._cost_sum = torch.zeros((n, h, w), dtype=dt)
        self._seen = torch.zeros((n, h, w), dtype=dt)

    def add(self, source: Tensor, k_source: Tensor, world_from_source: Tensor) -> None:
        """Add one source view's matching cost.

        Args:
            source: (h, w) float grey image, the reference's size.
            k_source: (3, 3) float intrinsics at that size, pixels.
            world_from_source: (4, 4) float pose, metres.
        """
        h, w = self._cost_sum.shape[-2:]
        if tuple(source.shape) != (h, w):
            raise ValueError(f"a source must be ({h}, {w}), got {tuple(source.shape)}")
        if tuple(k_source.shape) != (3, 3) or tuple(world_from_source.shape) != (4, 4):
            raise ValueError(f"a source's intrinsics and pose must be (3, 3) and (4, 4), got "
                             f"{tuple(k_source.shape)} and {tuple(world_from_source.shape)}")
        dt = torch.float32
        r = self.config.ncc_radius
        hg = h + 2 * r
        # Source-from-reference: a point x_ref = d * ray maps to R x_ref + t in the
        # source camera, at pixel (q0 / q2, q1 / q2) with q = d * (K_s R ray) + K_s t.
        # grid_sample's x = q0 / q2 * sx - 1 = (d * (sx A0 - A2) + (sx B0 - B2)) / q2 (y
        # likewise): per plane one multiply-add and one division for both coordinates.
        src_from_ref = torch.linalg.inv(world_from_source.to(torch.float64)[None])[0] @ \
            self._world_from_ref
        rot, trans = src_from_ref[:3, :3].to(dt), src_from_ref[:3, 3].to(dt)
        k_s = k_source.to(dt)
        a_i, b_i = self._rays @ rot.T @ k_s.T, k_s @ trans  # (P, 3), (3,)
        scale = torch.tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], dtype=dt)
        a_xy2 = (a_i[:, :2] * scale - a_i[:, 2:]).reshape(-1)  # (2P,): x, y of each pixel
        b_xy2 = (b_i[:2] * scale - b_i[2]).repeat(a_i.shape[0])  # (2P,)
        a_z2 = a_i[:, 2].repeat_interleave(2)  # (2P,)
        # z is affine in the pixel, so its corners bound it: only a plane that crosses
        # the source's image plane needs the z test.
        corners = a_i[[0, w - 1, (hg - 1) * w, hg * w - 1], 2]
        z_min = float((self._depth * corners + b_i[2]).min())
        src = source.to(dt)[None, None]
        # A few planes at a time (`_PLANE_CHUNK`): every step below is per plane, and a
        # chunk's tensors stay in cache where the whole volume's (48 planes at 90 x 120,
        # ~2 MB each) do not; the values are bit for bit those of one pass.
        for lo in range(0, self.config.num_planes, _PLANE_CHUNK):
            depth = self._depth[lo:lo + _PLANE_CHUNK]  # (n, 1)
            n = depth.shape[0]
            # x and y side by side ((n, 2P), grid_sample's layout), z twice to match.
            z = torch.addcmul(b_i[2], depth, a_z2)
            grid = torch.addcmul(b_xy2, depth, a_xy2).div_(z.clamp_min(1e-6))
            inside = (grid.abs() <= 1).view(n, -1, 2)
            ok = inside[..., 0] & inside[..., 1]  # (n, P)
            if z_min <= 1e-3:
                ok &= z[:, ::2] > 1e-3
            maps = torch.empty((3, n, hg, w), dtype=dt)
            b = maps[0]
            b.copy_(F.grid_sample(src.expand(n, 1, h, w), grid.view(n, hg, w, 2),
                                  mode="bilinear", padding_mode="border",
                                  align_corners=True)[:, 0])
            b[:, :r] = 0
            b[:, hg - r:] = 0
            torch.mul(b, b, out=maps[1])
            torch.mul(b, self._a_gaps, out=maps[2])
            sums = _stacked_window_sum(maps, r).mul_(self._inv_count)
            mu_b, mu_bb, mu_ab = sums.unbind(0)
            var_b = torch.addcmul(mu_bb, mu_b, mu_b, value=-1.0).clamp_min_(1e-6)
            ncc = torch.addcmul(mu_ab, self._mu_a, mu_b, value=-1.0) \
                .mul_(var_b.rsqrt_()).mul_(self._inv_sd_a)
            ok = ok.view(n, hg, w)[:, r:r + h]
            c = ncc[:, r:r + h].clamp_(-1.0, 1.0).neg_().add_(1.0).mul_(ok)
            self._cost_sum[lo:lo + n] += c
            self._seen[lo:lo + n] += ok
        self.sources += 1

    def result(self) -> tuple[Tensor, Tensor]:
        """The depth from the sources added so far (at least one).

        Returns:
            depth_m: (h, w) float32 z-depth, metres; 0 where unknown (no source sees the
            pixel, or its best cost is above `config.max_cost`).
            cost: (h, w) float32 best cost (2 where no source sees the pixel).
        """
        if self.sources < 1:
            raise ValueError("the plane sweep needs at least one source view")
        config, seen, planes = self.config, self._seen, self._planes
        n = config.num_planes
        cost = torch.where(seen > 0, self._cost_sum / seen.clamp_min(1.0),
                           torch.full_like(self._cost_sum, 2.0))
        if config.aggregate_radius > 0:
            ra = config.aggregate_radius
            cost = _window_sum(cost, ra) / _window_count(tuple(cost.shape[-2:]), ra)
        # The best plane, moved to the vertex of the parabola through it and its two
        # neighbours (planes are equally spaced in inverse depth).
        best_cost, best = cost.min(0)
        lo, hi = (best - 1).clamp_min(0), (best + 1).clamp_max(n - 1)
        c0 = cost.gather(0, lo[None])[0]
        c2 = cost.gather(0, hi[None])[0]
        denom = c0 - 2 * best_cost + c2
        inner = (best > 0) & (best < n - 1) & (denom > 1e-6)
        shift = torch.where(inner, 0.5 * (c0 - c2) / denom.clamp_min(1e-6),
                            torch.zeros_like(denom)).clamp(-0.5, 0.5)
        inv_best = planes[best] + shift * float(planes[1] - planes[0])
        out = 1.0 / inv_best.clamp(self._inv_lo * 0.5, self._inv_hi * 2.0)
        known = (seen.amax(0) > 0) & (best_cost <= config.max_cost)
        out = torch.where(known, out, torch.zeros_like(out))
        return out.float(), best_cost.float()


def plane_sweep_depth(ref: Tensor, sources: Tensor, k_ref: Tensor, k_sources: Tensor,
                      world_from_ref: Tensor, world_from_sources: Tensor,
                      config: MvsConfig = MvsConfig()) -> tuple[Tensor, Tensor]:
    """Depth of the reference view by a fronto-parallel plane sweep over all its sources
    at once (`PlaneSweep`, which this wraps).

    Args:
        ref: (h, w) float grey image in [0, 1] at `config.size`.
        sources: (S, h, w) float grey images, same size.
        k_ref: (3, 3) float intrinsics of the reference at that size, pixels.
        k_sources: (S, 3, 3) float intrinsics of the sources.
        world_from_ref: (4, 4) float pose, metres, OpenCV camera axes.
        world_from_sources: (S, 4, 4) float poses.
    Returns:
        depth_m: (h, w) float32 z-depth, metres; 0 where unknown (no source sees the
        pixel, or its best cost is above `config.max_cost`).
        cost: (h, w) float32 best cost (2 where no source sees the pixel).
    """
    if ref.dim() != 2:
        raise ValueError(f"ref must be (h, w), got {tuple(ref.shape)}")
    h, w = ref.shape
    if sources.dim() != 3 or tuple(sources.shape[1:]) != (h, w):
        raise ValueError(f"sources must be (S, {h}, {w}), got {tuple(sources.shape)}")
    s = sources.shape[0]
    if s < 1:
        raise ValueError("the plane sweep needs at least one source view")
    if tuple(k_ref.shape) != (3, 3) or tuple(k_sources.shape) != (s, 3, 3):
        raise ValueError(f"intrinsics must be (3, 3) and ({s}, 3, 3), got "
                         f"{tuple(k_ref.shape)} and {tuple(k_sources.shape)}")
    if tuple(world_from_ref.shape) != (4, 4) or tuple(world_from_sources.shape) != (s, 4, 4):
        raise ValueError(f"poses must be (4, 4) and ({s}, 4, 4), got "
                         f"{tuple(world_from_ref.shape)} and {tuple(world_from_sources.shape)}")
    sweep = PlaneSweep(ref, k_ref, world_from_ref, config)
    for i in range(s):
        sweep.add(sources[i], k_sources[i], world_from_sources[i])
    return sweep.result()


def grey(image: np.ndarray, size: tuple[int, int]) -> Tensor:
    """(H, W, 3) uint8 RGB -> (h, w) float32 grey in [0, 1] at `size` = (h, w)."""
    # cv2 is imported where images are resized: `pipeline.run` imports this module at its
    # top.
    import cv2

    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3), got {image.shape}")
    g = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    h, w = size
    if g.shape != (h, w):
        interp = cv2.INTER_AREA if h < g.shape[0] else cv2.INTER_LINEAR
        g = cv2.resize(g, (w, h), interpolation=interp)
    return torch.from_numpy(g.astype(np.float32) / 255.0)


def view_depth(images: Sequence[np.ndarray], intrinsics: Sequence, world_from_cam: np.ndarray,
               ref: int, config: MvsConfig = MvsConfig()) -> tuple[np.ndarray, object] | None:
    """Depth of frame `ref` of a posed sequence from its neighbours (`pick_sources`).

    Args:
        images: the sequence's (H, W, 3) uint8 RGB images, or their (h, w) `grey` images at
            `config.size` (only `ref` and its sources are read).
        intrinsics: their `eprecon.geometry.camera.Intrinsics`.
        world_from_cam: (N, 4, 4) float poses, metres.
    Returns:
        ((h, w) float32 metres at `config.size`, 0 = unknown; the `Intrinsics` of that
        grid), or None when no neighbour qualifies as a source.
    """
    src = pick_sources(world_from_cam, ref, config)
    if not src:
        return None
    h, w = config.size
    k_ref = intrinsics[ref].resized(w, h)
    ks = [intrinsics[j].resized(w, h) for j in src]
    poses = torch.from_numpy(np.asarray(world_from_cam, np.float64))
    def g(i: int) -> Tensor:
        im = images[i]
        return im if isinstance(im, Tensor) else grey(im, config.size)

    depth, _ = plane_sweep_depth(
        g(ref), torch.stack([g(j) for j in src]),
        k_ref.matrix(torch.float32), torch.stack([k.matrix(torch.float32) for k in ks]),
        poses[ref], poses[src], config)
    return depth.numpy(), k_ref
