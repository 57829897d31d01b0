"""Sparse 3D convolutions on `SparseVoxelTensor`, in pure PyTorch.

Weights are `(K, C_in, C_out)` with `K = k**3`; offset index `k = t0 * k**2 + t1 * k + t2`
for the kernel cell `(t0, t1, t2)`, the same cell order as a dense `conv3d` weight
`(C_out, C_in, k, k, k)` (use `w.permute(2, 3, 4, 1, 0).reshape(K, C_in, C_out)`) or a
`conv_transpose3d` weight `(C_in, C_out, k, k, k)` (`w.permute(2, 3, 4, 0, 1)...`).

Every op equals its dense counterpart evaluated on the output voxels, with zeros where
there is no input voxel:

- `submanifold_conv3d`: `conv3d(padding=dilation * (k - 1) // 2, dilation=dilation)`,
  output voxels == input voxels.
- `sparse_conv3d_down`: `conv3d(kernel_size=k, stride=s, padding=(k - 1) // 2)`, i.e.
  kernel 2 / padding 0 or kernel 3 / padding 1 for stride 2. The output voxels are
  `unique(floor(coords / s))` for every kernel size: each holds an input voxel in its
  receptive field, and the coarse grid is the same whichever kernel made it (dense outputs
  whose receptive field only reaches an input from the side, possible for kernel 3, are
  not produced).
- `sparse_conv_transpose3d_up`: `conv_transpose3d(kernel_size=k, stride=s,
  padding=(k - 1) // 2)`; the output voxels are `out_coords` when given, else every voxel
  the kernel reaches (`s * c + t - (k - 1) // 2`, the 8 children of each voxel for k = s = 2).

Compute ("pairs"): the convs gather the input rows of each kernel offset, multiply by that
offset's weight and index_add the products into the output; every offset's map is injective,
so no index_add_ call sees a repeated row. The submanifold conv can instead use a
row-chunked im2col ("im2col"), `(rows, K * C_in) @ (K * C_in, C_out)` per chunk, whose input
gradient is the same im2col on the (symmetric) neighbour table with the flipped kernel:
gathers only, no scatter, and the chunks bound the memory. On the 70k voxel surface
benchmark (benchmarks/sparse_conv.py) im2col measured 10-40% faster than pairs in bfloat16
and 0-40% slower in float32 (where the K blocking below costs it most), so
`method="auto"` picks im2col for bfloat16/float16 and pairs otherwise. Autograd is by hand
(`torch.autograd.Function`), so only feats and weight are saved, not the gathered rows.

Determinism: results are bit-identical between runs and between thread counts. That needs
more than collision-free scatters: MKL (and oneDNN for bfloat16) split long matmul reductions
across threads, so a plain `mm` with K = 864 already changes its rounding between 1 and 2
threads. Every matmul here therefore reduces over at most `_MAX_TERMS` = 128 terms (K
blocks for the forward, row blocks for the weight gradient), with the partial results added
in a fixed order; single-column products are padded to two columns (MKL's gemv path is not
thread-count invariant either), and the bias gradient is a pairwise tree of adds rather than
`sum(0)` (which splits one long column across threads). This was checked on this machine's
MKL/oneDNN for 1-8 threads; it is not a documented BLAS guarantee. bfloat16/float16 inputs
are multiplied in their dtype and the partial products accumulated in float32.

Modules: `kernel_maps` (which input voxel each output reads), `compute` (the matmuls and
their autograd), `functional` (the convs as functions), `modules` (as `nn.Module`s).
"""

from eprecon.geometry.sparse_conv.functional import (
    sparse_conv3d_down,
    sparse_conv_transpose3d_up,
    submanifold_conv3d,
)
from eprecon.geometry.sparse_conv.kernel_maps import (
    downsample_kernel_map,
    kernel_offsets,
    submanifold_kernel_map,
    upsample_kernel_map,
)
from eprecon.geometry.sparse_conv.modules import (
    SparseConvDown3d,
    SparseConvTransposeUp3d,
    SparseModule,
    SparseSequential,
    SubmanifoldConv3d,
)

__all__ = [
    "SparseConvDown3d",
    "SparseConvTransposeUp3d",
    "SparseModule",
    "SparseSequential",
    "SubmanifoldConv3d",
    "downsample_kernel_map",
    "kernel_offsets",
    "sparse_conv3d_down",
    "sparse_conv_transpose3d_up",
    "submanifold_conv3d",
    "submanifold_kernel_map",
    "upsample_kernel_map",
]
