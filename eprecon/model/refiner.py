"""The scene's voxel classes refined from their context in the fused scene (beyond the
paper; run whenever the scene is published, `eprecon.fusion.online`).

Each fragment labels its voxels from what its 9 views saw (the semantic cue); nothing
there knows that a wall runs up from the floor, that a bed's top is 0.5 m high with
floor around it, or that a voxel with the floor above it cannot be floor. The fused
scene holds that context. `SceneRefiner` is a per-voxel MLP over features that
summarise a voxel's surroundings in the fused scene: its own class; the class
histograms and occupancy of boxes 1, 3 and 7 cells wide around it (cells of
`cell_voxels` voxels: 8, 24 and 56 cm for 4 cm voxels); the same of a column above and
one below it (`column_cells` wide, `column_height_cells` tall); its height above the
floor, its TSDF normal, its horizontal distance from the edge of the scene's extent and
its TSDF. It predicts the voxel's class again.

Why these and not more: in a prototype on 6 validation rooms (the cue network's classes
of 2026-12-17),
adding boxes 15 and 31 cells wide and no dropout let the MLP memorise the training rooms
(training loss 0.12, validation voxel mIoU 19.4) where this set with dropout reached
22.0 (16.5 before it); see `docs/findings.md`.

    feats = refiner_features(coords, tsdf, semantic, 0.04, floor_z, RefinerConfig())
    logits = SceneRefiner(RefinerConfig())(feats)       # (V, 20)

Counting is done with a 3D summed-area table over the scene's bounding box of cells
(C + 1 channels per cell, 8 cm cells: a 10 x 10 x 3 m room is 125 x 125 x 38 cells,
13 MB a channel group) and eight lookups per box and voxel.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from eprecon.data.labels import NUM_CLASSES, SCANNET20_IDS
from eprecon.geometry.normals import tsdf_normals
from eprecon.machine import native_bf16, onednn_linear_op

# `SceneRefiner.classes` pads each batch to a multiple of this many rows. Why: oneDNN,
# which runs its products, compiles and keeps code for every new shape; voxel counts that
# change with every fragment grew a 20-minute walk's memory from 0.9 to 1.9 GB
# (2026-12-25), while padded rows keep the shapes to 8 per batch size.
_ROW_QUANTUM = 512

__all__ = ["RefinerConfig", "SceneRefiner", "class_index", "edge_features", "join_refiners",
           "refiner_features"]


@dataclass(frozen=True)
class RefinerConfig:
    """Sizes of the scene refiner.

    Attributes:
        cell_voxels: fine voxels per cell side for the context counts (2: 8 cm cells at
            4 cm voxels).
        box_cells: odd widths, in cells, of the cubes centred on a voxel's cell (1, 3, 7:
            8, 24, 56 cm).
        column_cells: odd width, in cells, of the columns above and below a voxel.
        column_height_cells: their height, in cells (8: 64 cm for 8 cm cells).
        edge_clip_m: the distance-to-edge feature is clipped here, metres.
        hidden: width of the MLP's two hidden layers.
        dropout: probability of zeroing a hidden unit, after each hidden layer, in
            training; in [0, 1).
        num_classes: classes predicted (ScanNet-20: 20).
        members: MLPs of this shape, each with its own feature normalisation, whose class
            log-probabilities are averaged at inference (an ensemble; `join_refiners`
            makes one from trained refiners). Training trains single refiners (1).
    """

    cell_voxels: int = 2
    box_cells: tuple[int, ...] = (1, 3, 7)
    column_cells: int = 7
    column_height_cells: int = 8
    edge_clip_m: float = 3.0
    hidden: int = 256
    dropout: float = 0.3
    num_classes: int = NUM_CLASSES
    members: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.members, bool) or not isinstance(self.members, int) \
                or self.members < 1:
            raise ValueError(f"RefinerConfig.members must be an integer >= 1, got "
                             f"{self.members!r}")
        widths = (*self.box_cells, self.column_cells)
        if self.cell_voxels < 1 or any(w < 1 or w % 2 == 0 for w in widths):
            raise ValueError(f"RefinerConfig needs cell_voxels >= 1 and odd widths >= 1, got "
                             f"{self.cell_voxels}, {self.box_cells}, {self.column_cells}")
        if self.column_height_cells < 1 or self.hidden < 1 or not 0 <= self.dropout < 1:
            raise ValueError(f"RefinerConfig needs column_height_cells >= 1, hidden >= 1 and "
                             f"dropout in [0, 1), got {self.column_height_cells}, "
                             f"{self.hidden}, {self.dropout}")

    @property
    def context_cells(self) -> tuple[int, int]:
        """(horizontal, vertical) reach of a voxel's class counts, cells: the counts of a
        voxel in cell c read the cells within c +- these along x, y / along z."""
        r = max(max(self.box_cells) // 2, self.column_cells // 2)
        return r, max(self.column_height_cells, r)

    @property
    def context_voxels(self) -> tuple[int, int]:
        """(horizontal, vertical) reach of a voxel's features, fine voxels: voxels
        farther than this along x / y or along z do not change them."""
        r = max(max(self.box_cells) // 2, self.column_cells // 2)
        cv = self.cell_voxels
        return (r + 1) * cv, (max(self.column_height_cells, r) + 1) * cv

    @property
    def num_features(self) -> int:
        groups = len(self.box_cells) + 2  # boxes, column above, column below
        return (self.num_classes + 1) * (1 + groups) + groups + 8


def class_index(nyu40: Tensor) -> Tensor:
    """(...) NYU40 ids -> (...) int64 0 (none or not one of the 20) or 1..20 (benchmark
    order)."""
    lut = torch.zeros(256, dtype=torch.int64)
    lut[list(SCANNET20_IDS)] = torch.arange(1, NUM_CLASSES + 1)
    return lut[nyu40.long().clamp(0, 255)]


def _box_sums(table: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Sums over the cell boxes [lo, hi) (clipped to the grid) of a summed-area table.

    table: (X + 1, Y + 1, Z + 1, C), table[i, j, k] = sum of cells < (i, j, k).
    lo, hi: (N, 3) int64 cell bounds. Returns (N, C).
    """
    lim = torch.tensor(table.shape[:3], dtype=torch.int64) - 1
    lo = torch.minimum(lo.clamp(min=0), lim)
    hi = torch.maximum(torch.minimum(hi.clamp(min=0), lim), lo)
    out = torch.zeros(lo.shape[0], table.shape[3], dtype=table.dtype)
    for sx, ix in ((1, hi[:, 0]), (-1, lo[:, 0])):
        for sy, iy in ((1, hi[:, 1]), (-1, lo[:, 1])):
            for sz, iz in ((1, hi[:, 2]), (-1, lo[:, 2])):
                out += (sx * sy * sz) * table[ix, iy, iz]
    return out


def refiner_features(coords: Tensor, tsdf: Tensor, semantic: Tensor, voxel_size_m: float,
                     floor_z: int | None, config: RefinerConfig = RefinerConfig(),
                     xy_bounds: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Context features of a fused scene's voxels (see the module docstring).

    Args:
        coords: (V, 3) int64 global voxel indices, unique, +z up. tsdf: (V,) float TSDF
            there (in truncation units). semantic: (V,) int64 NYU40 ids (0 = none).
        voxel_size_m: the voxels' size, metres.
        floor_z: the floor's z voxel index, or None (the lowest voxel is used).
        config: the feature sizes.
        xy_bounds: (2,) int64 minimum and maximum x, y voxel index of the whole scene,
            when `coords` are a part of it (the distance-to-edge feature is the scene's);
            None: those of `coords`.
    Returns:
        (V, config.num_features) float32.
    """
    if coords.dim() != 2 or coords.shape[1] != 3:
        raise ValueError(f"coords must be (V, 3), got {tuple(coords.shape)}")
    v = coords.shape[0]
    if tsdf.shape != (v,) or semantic.shape != (v,):
        raise ValueError(f"tsdf and semantic must be ({v},), got {tuple(tsdf.shape)} and "
                         f"{tuple(semantic.shape)}")
    if not voxel_size_m > 0:
        raise ValueError(f"voxel_size_m must be > 0, got {voxel_size_m}")
    nc = config.num_classes + 1
    if v == 0:
        return torch.zeros(0, config.num_features)
    coords = coords.long()
    cls = class_index(semantic)
    cells = torch.div(coords, config.cell_voxels, rounding_mode="floor")
    cells = cells - cells.min(0).values
    dims = (cells.max(0).values + 1).tolist()
    flat = ((cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]) * nc + cls
    # Counts are integers below 2^24, exact in float32.
    table = torch.zeros(dims[0] + 1, dims[1] + 1, dims[2] + 1, nc)
    inner = torch.zeros(dims[0] * dims[1] * dims[2] * nc)
    inner.index_add_(0, flat, torch.ones(v))
    table[1:, 1:, 1:] = inner.view(*dims, nc).cumsum(0).cumsum(1).cumsum(2)
    del inner

    cell_vox = config.cell_voxels ** 3
    feats = [nn.functional.one_hot(cls, nc).float()]
    # The context counts depend on a voxel's cell only: computed once per occupied cell
    # (a surface fills 2-4 of a cell's 8 voxels).
    cell_flat = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    cell_ids, of_voxel = torch.unique(cell_flat, return_inverse=True)
    ucells = torch.stack([cell_ids // (dims[1] * dims[2]), (cell_ids // dims[2]) % dims[1],
                          cell_ids % dims[2]], 1)

    def counted(lo: Tensor, hi: Tensor, volume_cells: int) -> None:
        b = _box_sums(table, lo, hi)
        n = b.sum(1, keepdim=True)
        feats.append((b / n.clamp(min=1))[of_voxel])
        feats.append((torch.log1p(n) / math.log1p(volume_cells * cell_vox))[of_voxel])

    for w in config.box_cells:
        r = w // 2
        counted(ucells - r, ucells + r + 1, w ** 3)
    r, h = config.column_cells // 2, config.column_height_cells
    counted(ucells + torch.tensor([-r, -r, 1]), ucells + torch.tensor([r + 1, r + 1, h + 1]),
            config.column_cells ** 2 * h)
    counted(ucells + torch.tensor([-r, -r, -h]), ucells + torch.tensor([r + 1, r + 1, 0]),
            config.column_cells ** 2 * h)

    z = coords[:, 2].float()
    base = float(floor_z) if floor_z is not None else float(z.min())
    height = (z - base) * voxel_size_m
    normal = tsdf_normals(coords, tsdf.float(), coords)
    if xy_bounds is None:
        xy_bounds = (coords[:, :2].min(0).values, coords[:, :2].max(0).values)
    edge = edge_features(coords, xy_bounds, voxel_size_m, config)
    feats.append(torch.stack([
        height, height.clamp(0, 3) ** 2 / 3, normal[:, 0].abs(), normal[:, 1].abs(),
        normal[:, 2], edge[:, 0], edge[:, 1], tsdf.float()], 1))
    return torch.cat(feats, 1)


def edge_features(coords: Tensor, xy_bounds: tuple[Tensor, Tensor], voxel_size_m: float,
                  config: RefinerConfig = RefinerConfig()) -> Tensor:
    """The distance-to-edge features of `refiner_features`: (V, 2) float32, the distance
    in metres from each voxel to the nearest side of the scene's x, y extent, clipped at
    `config.edge_clip_m`, and whether it is under 0.3 m.

    Args:
        coords: (V, 3) int64 global voxel indices.
        xy_bounds: (2,) int64 minimum and maximum x, y voxel index of the scene.
    """
    xy = coords[:, :2].float() * voxel_size_m
    lo_xy, hi_xy = (b.float() * voxel_size_m for b in xy_bounds)
    edge = torch.minimum(xy - lo_xy, hi_xy - xy).min(1).values
    return torch.stack([edge.clamp(max=config.edge_clip_m), (edge < 0.3).float()], 1)


def _mlp(config: RefinerConfig) -> nn.Sequential:
    f, h = config.num_features, config.hidden
    return nn.Sequential(nn.Linear(f, h), nn.ReLU(), nn.Dropout(config.dropout),
                         nn.Linear(h, h), nn.ReLU(), nn.Dropout(config.dropout),
                         nn.Linear(h, config.num_classes))


class _Member(nn.Module):
    """One more MLP of an ensemble, with its own feature normalisation."""

    def __init__(self, config: RefinerConfig) -> None:
        super().__init__()
        self.register_buffer("feature_mean", torch.zeros(config.num_features))
        self.register_buffer("feature_std", torch.ones(config.num_features))
        self.mlp = _mlp(config)

    def forward(self, features: Tensor) -> Tensor:
        return self.mlp((features - self.feature_mean) / self.feature_std)


class SceneRefiner(nn.Module):
    """Per-voxel MLP: `refiner_features` -> class logits (V, num_classes), benchmark
    order. The features are standardised by buffers set from the training data
    (`set_normalisation`). With `config.members` > 1, an ensemble: the first MLP keeps
    the names of a single refiner (`mlp`, `feature_mean`, `feature_std`), the others are
    `members.*`, and the output is the mean of their class log-probabilities."""

    def __init__(self, config: RefinerConfig = RefinerConfig()) -> None:
        super().__init__()
        self.config = config
        f = config.num_features
        self.register_buffer("feature_mean", torch.zeros(f))
        self.register_buffer("feature_std", torch.ones(f))
        self.mlp = _mlp(config)
        self.members = nn.ModuleList(_Member(config) for _ in range(config.members - 1))

    def set_normalisation(self, features: Tensor) -> None:
        """Standardise by the mean and spread of (N, F) training features (a single
        refiner's: an ensemble is joined from trained ones)."""
        if self.config.members != 1:
            raise ValueError("set_normalisation is for a single refiner (members 1)")
        self.feature_mean.copy_(features.mean(0))
        self.feature_std.copy_(features.std(0).clamp(min=1e-3))

    def forward(self, features: Tensor) -> Tensor:
        """(V, F) float features -> (V, num_classes) logits (an ensemble's: the mean
        log-probabilities of its members)."""
        if features.dim() != 2 or features.shape[1] != self.config.num_features:
            raise ValueError(f"features must be (V, {self.config.num_features}), got "
                             f"{tuple(features.shape)}")
        out = self.mlp((features - self.feature_mean) / self.feature_std)
        if not len(self.members):
            return out
        out = out.log_softmax(1)
        for member in self.members:
            out = out + member(features).log_softmax(1)
        return out / (len(self.members) + 1)

    @torch.no_grad()
    def classes(self, features: Tensor, batch: int = 4096,
                dtype: torch.dtype | None = None) -> Tensor:
        """(V, F) features -> (V,) int64 NYU40 ids of the most likely class, as `forward`
        in eval mode gives them (dropout off, whatever the module's mode).

        `dtype`: of the matrix products (the log-softmax and the sum are fp32); None:
        bfloat16 where the CPU multiplies it in hardware (`eprecon.machine.native_bf16`),
        else float32. The products go through oneDNN where torch has it (`_linear`).
        Measured 2026-12-25 (AMD EPYC with AVX-512 and AVX512-BF16, 2 threads, the shipped
        five members): on the finished scenes of two generated rooms (86k and 100k voxels)
        bf16 350 / 495 ms against 1334 / 1398 ms for fp32 through torch's BLAS, the same
        class at 99.88 % of the voxels (the others near ties); on 100k voxels fp32 through
        oneDNN 515-595 ms against 892-1025 ms through the BLAS (MKL takes a generic code
        path on AMD CPUs), the same class at every voxel.

        Every member at once: the feature normalisations folded into the first layers,
        the members' first layers one matrix product, in batches of `batch` voxels, small
        enough to stay in cache. Why: the end of a sequence, and the online scene after
        every fragment, spend most of their time here; 1.8x faster than calling each
        member (2026-12-23, five members, 136k voxels, 2 threads: 1.45 s against 2.6 s,
        the same classes).
        """
        if features.dim() != 2 or features.shape[1] != self.config.num_features:
            raise ValueError(f"features must be (V, {self.config.num_features}), got "
                             f"{tuple(features.shape)}")
        ids = torch.tensor(SCANNET20_IDS, dtype=torch.int64)
        if len(features) == 0:
            return torch.zeros(0, dtype=torch.int64)
        if dtype is None:
            dtype = torch.bfloat16 if native_bf16() else torch.float32
        parts = [(self.feature_mean, self.feature_std, self.mlp)] + \
            [(m.feature_mean, m.feature_std, m.mlp) for m in self.members]
        first = [mlp[0].weight / std for _, std, mlp in parts]
        w1 = torch.cat(first, 0).to(dtype).contiguous()  # (M * H, F)
        b1 = torch.cat([mlp[0].bias - w @ mean for (mean, _, mlp), w in zip(parts, first)])
        b1 = b1.to(dtype)
        later = [tuple(t.to(dtype).contiguous() for t in (mlp[3].weight, mlp[3].bias,
                                                          mlp[6].weight, mlp[6].bias))
                 for _, _, mlp in parts]
        h = self.config.hidden
        out = []
        for i in range(0, len(features), batch):
            x = features[i:i + batch].to(dtype)
            rows = len(x)
            padded = -(-rows // _ROW_QUANTUM) * _ROW_QUANTUM
            if padded != rows:  # rows are independent: zero rows change no other row
                x = torch.cat([x, x.new_zeros((padded - rows, x.shape[1]))])
            y = _linear(x, w1, b1, relu=True)
            total = None
            for j, (w2, b2, w3, b3) in enumerate(later):
                z = _linear(_linear(y[:, j * h:(j + 1) * h], w2, b2, relu=True), w3, b3,
                            relu=False)[:rows].float()
                if len(later) > 1:
                    z = z.log_softmax(1)
                total = z if total is None else total + z
            out.append(total.argmax(1))
        return ids[torch.cat(out)]


def _linear(x: Tensor, weight: Tensor, bias: Tensor, relu: bool) -> Tensor:
    """`x @ weight.T + bias` (then ReLU) in x's dtype: x (N, K), weight (O, K), bias (O,)
    -> (N, O). Through oneDNN's linear op where torch has it (`SceneRefiner.classes`:
    faster than the BLAS on AMD CPUs, the same classes), else torch's `addmm`."""
    op = onednn_linear_op()
    if op is not None:
        return op(x, weight, bias, "relu" if relu else "none", [], "")
    y = torch.addmm(bias, x, weight.T)
    return y.clamp_(min=0) if relu else y


def join_refiners(refiners: list[SceneRefiner]) -> SceneRefiner:
    """An ensemble (`RefinerConfig.members`) of trained refiners of one shape, each with
    its own normalisation; an ensemble given is taken apart into its members first.

    Why: a refiner trained on the scenes its network reconstructs of its own training
    rooms learns from classes cleaner than new rooms give, one trained on rooms the
    network never saw learns their errors but from fewer rooms; measured 2026-12-18,
    the mean of the two beat either alone on 12 unseen rooms.

    Raises:
        ValueError: no refiner, or refiners of different shapes.
    """

    if not refiners:
        raise ValueError("join_refiners needs at least one refiner")
    shape = dataclasses.replace(refiners[0].config, members=1)
    parts: list[tuple[Tensor, Tensor, nn.Sequential]] = []
    for r in refiners:
        if dataclasses.replace(r.config, members=1) != shape:
            raise ValueError(f"join_refiners needs refiners of one shape, got {shape} and "
                             f"{r.config}")
        parts.append((r.feature_mean, r.feature_std, r.mlp))
        parts.extend((m.feature_mean, m.feature_std, m.mlp) for m in r.members)
    out = SceneRefiner(dataclasses.replace(shape, members=len(parts)))
    targets = [out, *out.members]
    with torch.no_grad():
        for target, (mean, std, mlp) in zip(targets, parts):
            target.feature_mean.copy_(mean)
            target.feature_std.copy_(std)
            target.mlp.load_state_dict(mlp.state_dict())
    return out.eval()
