"""The sparse convs as `nn.Module`s, and `SparseSequential`."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from eprecon.geometry.sparse import CoordinateCache, SparseVoxelTensor
from eprecon.geometry.sparse_conv.functional import (
    sparse_conv3d_down,
    sparse_conv_transpose3d_up,
    submanifold_conv3d,
)
from eprecon.geometry.sparse_conv.kernel_maps import _check_pos_int


class SparseModule(nn.Module):
    """Base of modules whose forward takes and returns a SparseVoxelTensor."""


class _SparseConvBase(SparseModule):
    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        bias: bool,
        device: torch.device | str | None,
        dtype: torch.dtype | None,
    ) -> None:
        super().__init__()
        _check_pos_int(in_channels, "in_channels")
        _check_pos_int(out_channels, "out_channels")
        _check_pos_int(kernel_size, "kernel_size")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        factory = {"device": device, "dtype": dtype}
        self.weight = nn.Parameter(
            torch.empty((kernel_size**3, in_channels, out_channels), **factory)
        )
        self.bias = nn.Parameter(torch.empty(out_channels, **factory)) if bias else None
        self.reset_parameters()

    def _params_for(self, x: SparseVoxelTensor
                    ) -> tuple[SparseVoxelTensor, Tensor, Tensor | None]:
        """Inputs and parameters in one dtype. Under autocast (CPU or CUDA) that is the
        autocast dtype, as for nn.Conv3d: the functional ops require matching dtypes, and
        autocast cannot cast for them because they are not dispatcher ops."""
        dev = x.feats.device.type
        if dev in ("cpu", "cuda") and torch.is_autocast_enabled(dev):
            dt = torch.get_autocast_dtype(dev)
            if x.feats.dtype != dt:
                x = x.replace_feats(x.feats.to(dt))
            bias = None if self.bias is None else self.bias.to(dt)
            return x, self.weight.to(dt), bias
        return x, self.weight, self.bias

    def reset_parameters(self) -> None:
        # nn.Conv3d's default (kaiming_uniform with a = sqrt(5)): U(-1/sqrt(fan_in), ..).
        bound = 1.0 / math.sqrt(self.weight.shape[0] * self.in_channels)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"bias={self.bias is not None}"
        )


class SubmanifoldConv3d(_SparseConvBase):
    """Module form of `submanifold_conv3d`; weight (k**3, C_in, C_out), bias (C_out,)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        dilation: int = 1,
        bias: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        if kernel_size % 2 == 0:
            raise ValueError(f"SubmanifoldConv3d needs an odd kernel_size, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, bias, device, dtype)
        self.dilation = _check_pos_int(dilation, "dilation")

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        x, weight, bias = self._params_for(x)
        return submanifold_conv3d(x, weight, bias, self.dilation)


class SparseConvDown3d(_SparseConvBase):
    """Module form of `sparse_conv3d_down` (kernel 2 or 3, stride 2 by default)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, bias, device, dtype)
        self.stride = _check_pos_int(stride, "stride")

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        x, weight, bias = self._params_for(x)
        return sparse_conv3d_down(x, weight, bias, self.kernel_size, self.stride)


class SparseConvTransposeUp3d(_SparseConvBase):
    """Module form of `sparse_conv_transpose3d_up`; `forward(x, out_coords=None)`."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, bias, device, dtype)
        self.stride = _check_pos_int(stride, "stride")

    def forward(
        self,
        x: SparseVoxelTensor,
        out_coords: Tensor | SparseVoxelTensor | CoordinateCache | None = None,
    ) -> SparseVoxelTensor:
        x, weight, bias = self._params_for(x)
        return sparse_conv_transpose3d_up(
            x, weight, bias, self.kernel_size, self.stride, out_coords
        )


class SparseSequential(nn.Sequential):
    """nn.Sequential over a SparseVoxelTensor: SparseModules get the tensor, any other
    module (BatchNorm1d, ReLU, Linear, ...) is applied to its (N, C) feats."""

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:  # type: ignore[override]
        for module in self:
            x = module(x) if isinstance(module, SparseModule) else x.apply_feats(module)
        return x
