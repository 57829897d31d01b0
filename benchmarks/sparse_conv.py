"""Benchmark: submanifold sparse conv vs dense conv3d on a surface-like scene (CPU).

Builds ~70k voxels on a 96^3 grid shaped like a reconstructed room (the walls, floor and
ceiling of a box plus a few boxes and spheres, 1-2 voxels thick) and times, for float32 and
bfloat16 with 1 and 2 torch threads, a 3x3x3 submanifold conv (forward, forward+backward)
against dense `conv3d` on the full grid, plus the kernel-map build (uncached vs cached).
Both submanifold methods are timed: "im2col" (chunked im2col) and "pairs" (per-offset
gather/matmul/index_add); `method="auto"` picks one per dtype.

    .venv/bin/python benchmarks/sparse_conv.py [--voxels 70000 --grid 96 --channels 32]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from eprecon.geometry.sparse import SparseVoxelTensor
from eprecon.geometry.sparse_conv import submanifold_conv3d, submanifold_kernel_map


def surface_scene(grid: int, voxels: int, seed: int = 0) -> torch.Tensor:
    """Voxel coordinates of a room-like surface scene.

    Args:
        grid: edge length of the cubic grid.
        voxels: wanted number of voxels; the 1-voxel shells are grown inwards by a second
            layer (or randomly thinned) to reach it, up to what the shapes offer.
        seed: RNG seed.

    Returns:
        (M, 3) int64 unique coordinates in [0, grid), M <= voxels.
    """
    gen = torch.Generator().manual_seed(seed)
    r = torch.arange(grid, dtype=torch.float32) + 0.5
    p = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1)  # (G, G, G, 3) centres

    def box_sdf(lo: list[float], hi: list[float]) -> torch.Tensor:
        lo_t, hi_t = torch.tensor(lo) * grid, torch.tensor(hi) * grid
        c, h = (lo_t + hi_t) / 2, (hi_t - lo_t) / 2
        q = (p - c).abs() - h
        outside = q.clamp(min=0).norm(dim=-1)
        return outside + q.max(dim=-1).values.clamp(max=0)

    def sphere_sdf(c: list[float], rad: float) -> torch.Tensor:
        return (p - torch.tensor(c) * grid).norm(dim=-1) - rad * grid

    # Distances inside the room are negative; the shells are taken on both sides anyway.
    shapes = [
        box_sdf([0.03, 0.03, 0.03], [0.97, 0.97, 0.97]),  # the room
        box_sdf([0.1, 0.1, 0.03], [0.45, 0.35, 0.3]),  # a table-sized box on the floor
        box_sdf([0.6, 0.55, 0.03], [0.9, 0.9, 0.5]),  # a cupboard
        box_sdf([0.15, 0.6, 0.03], [0.35, 0.8, 0.2]),
        sphere_sdf([0.3, 0.25, 0.45], 0.1),
        sphere_sdf([0.7, 0.3, 0.25], 0.13),
        sphere_sdf([0.5, 0.7, 0.7], 0.08),
    ]
    dist = torch.stack(shapes).abs().min(dim=0).values
    layer1 = torch.nonzero(dist <= 0.5)
    layer2 = torch.nonzero((dist > 0.5) & (dist <= 1.5))
    if layer1.shape[0] >= voxels:
        keep = torch.randperm(layer1.shape[0], generator=gen)[:voxels]
        return layer1[keep]
    extra = torch.randperm(layer2.shape[0], generator=gen)[: voxels - layer1.shape[0]]
    return torch.cat([layer1, layer2[extra]], dim=0)


def _time_ms(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _bench_conv(
    x: SparseVoxelTensor, weight: torch.Tensor, dense_in: torch.Tensor, repeats: int
) -> list[tuple[str, float, float, float]]:
    """(pass, im2col ms, pairs ms, dense ms) at the current thread count."""
    c_in, c_out = weight.shape[1:]
    bias = torch.zeros(c_out, dtype=weight.dtype)
    w_dense = weight.reshape(3, 3, 3, c_in, c_out).permute(4, 3, 0, 1, 2).contiguous()

    def sparse_fwd(method: str) -> Callable[[], None]:
        def run() -> None:
            with torch.no_grad():
                submanifold_conv3d(x, weight, bias, method=method)

        return run

    def sparse_bwd(method: str) -> Callable[[], None]:
        def run() -> None:
            f = x.feats.detach().requires_grad_()
            w = weight.detach().requires_grad_()
            y = submanifold_conv3d(x.replace_feats(f), w, bias, method=method)
            y.feats.sum().backward()

        return run

    def dense_fwd() -> None:
        with torch.no_grad():
            F.conv3d(dense_in, w_dense, bias, padding=1)

    def dense_bwd() -> None:
        d = dense_in.detach().requires_grad_()
        w = w_dense.detach().requires_grad_()
        F.conv3d(d, w, bias, padding=1).sum().backward()

    # Dense is slow and steady: fewer repeats keep the whole run short.
    dense_repeats = max(1, repeats // 2)
    return [
        (
            name,
            _time_ms(sparse("im2col"), repeats),
            _time_ms(sparse("pairs"), repeats),
            _time_ms(dense, dense_repeats, warmup=1),
        )
        for name, sparse, dense in (
            ("fwd", sparse_fwd, dense_fwd),
            ("fwd+bwd", sparse_bwd, dense_bwd),
        )
    ]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--voxels", type=int, default=70_000)
    parser.add_argument("--grid", type=int, default=96)
    parser.add_argument("--channels", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    args = parser.parse_args(argv)

    old_threads = torch.get_num_threads()
    torch.manual_seed(0)
    g, c = args.grid, args.channels
    coords = surface_scene(g, args.voxels)
    n = coords.shape[0]
    print(f"scene: {n} voxels on a {g}^3 grid ({100 * n / g**3:.1f}% occupied), {c}->{c} ch")

    try:
        x0 = SparseVoxelTensor(coords, torch.zeros(n, 1))
        for threads in args.threads:
            torch.set_num_threads(threads)

            def build() -> None:
                submanifold_kernel_map(SparseVoxelTensor(coords, torch.zeros(n, 1)), 3)

            t_uncached = _time_ms(build, args.repeats, warmup=1)
            kmap = submanifold_kernel_map(x0, 3)
            t_cached = _time_ms(lambda: submanifold_kernel_map(x0, 3), args.repeats)
            print(
                f"3x3x3 kernel map, {threads} thread(s): uncached {t_uncached:.1f} ms "
                f"(incl. coordinate sort), cached {t_cached * 1e3:.1f} us; "
                f"{kmap.num_pairs / n:.1f} of 27 neighbours per voxel"
            )

        header = (
            f"{'dtype':>9} {'thr':>3} {'pass':>8} {'im2col ms':>10} {'pairs ms':>10} "
            f"{'dense ms':>10} {'dense/auto':>11}"
        )
        print(header)
        print("-" * len(header))
        for dtype_name in args.dtypes:
            dtype = getattr(torch, dtype_name)
            feats = torch.randn(n, c).to(dtype)
            weight = (torch.randn(27, c, c) / (27 * c) ** 0.5).to(dtype)
            x = SparseVoxelTensor.from_cache(x0.cache, feats)
            dense_in = x.to_dense((g, g, g))[None].contiguous()
            auto_im2col = dtype in (torch.bfloat16, torch.float16)
            for threads in args.threads:
                torch.set_num_threads(threads)
                for name, t_im2col, t_pairs, td in _bench_conv(x, weight, dense_in, args.repeats):
                    t_auto = t_im2col if auto_im2col else t_pairs
                    mark_i, mark_p = ("*", " ") if auto_im2col else (" ", "*")
                    print(
                        f"{dtype_name:>9} {threads:>3} {name:>8} {t_im2col:>9.1f}{mark_i} "
                        f"{t_pairs:>9.1f}{mark_p} {td:>10.1f} {td / t_auto:>10.1f}x"
                    )
        print("* = the method submanifold_conv3d(method='auto') uses for that dtype")
    finally:
        torch.set_num_threads(old_threads)


if __name__ == "__main__":
    main()
