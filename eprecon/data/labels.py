"""Class vocabulary: the 20 ScanNet benchmark classes as NYU40 ids, stuff vs things.

Meshes, images and predictions carry NYU40 ids (0 = unlabelled), as ScanNet's
`*_vh_clean_2.labels.ply` does. The model predicts one of the 20 benchmark classes (or
none); `nyu40_to_train` / `train_to_nyu40` convert between the two.
"""

from __future__ import annotations

import colorsys

import numpy as np

# (NYU40 id, name) of the ScanNet-20 benchmark classes, in benchmark order.
SCANNET20: tuple[tuple[int, str], ...] = (
    (1, "wall"), (2, "floor"), (3, "cabinet"), (4, "bed"), (5, "chair"), (6, "sofa"),
    (7, "table"), (8, "door"), (9, "window"), (10, "bookshelf"), (11, "picture"),
    (12, "counter"), (14, "desk"), (16, "curtain"), (24, "refrigerator"),
    (28, "shower curtain"), (33, "toilet"), (34, "sink"), (36, "bathtub"),
    (39, "otherfurniture"),
)
SCANNET20_IDS: tuple[int, ...] = tuple(i for i, _ in SCANNET20)
SCANNET20_NAMES: tuple[str, ...] = tuple(n for _, n in SCANNET20)
STUFF_IDS: tuple[int, ...] = (1, 2)  # wall, floor: one segment each, no instances
THING_IDS: tuple[int, ...] = tuple(i for i in SCANNET20_IDS if i not in STUFF_IDS)
# NYU40 ids used by the generator that are not benchmark classes (scored as ignored).
CEILING_ID = 22
IGNORE_TRAIN_ID = 255
NUM_CLASSES = len(SCANNET20)


def nyu40_name(nyu40_id: int) -> str:
    """The benchmark name of a NYU40 id, or 'nyu40:<id>' for ids outside the 20."""
    for i, n in SCANNET20:
        if i == nyu40_id:
            return n
    return "ceiling" if nyu40_id == CEILING_ID else f"nyu40:{nyu40_id}"


def nyu40_to_train(labels: np.ndarray) -> np.ndarray:
    """Map NYU40 ids to training ids 0..19 (benchmark order); others -> IGNORE_TRAIN_ID.

    Args:
        labels: (...) integer NYU40 ids.
    Returns:
        (...) int64 training ids.
    """
    lut = np.full(256, IGNORE_TRAIN_ID, dtype=np.int64)
    lut[list(SCANNET20_IDS)] = np.arange(NUM_CLASSES)
    labels = np.asarray(labels)
    out = np.full(labels.shape, IGNORE_TRAIN_ID, dtype=np.int64)
    ok = (labels >= 0) & (labels < 256)
    out[ok] = lut[labels[ok]]
    return out


def train_to_nyu40(train_ids: np.ndarray) -> np.ndarray:
    """Inverse of `nyu40_to_train`: training ids 0..19 -> NYU40 ids, anything else -> 0."""
    train_ids = np.asarray(train_ids)
    ids = np.asarray(SCANNET20_IDS, dtype=np.int64)
    out = np.zeros(train_ids.shape, dtype=np.int64)
    ok = (train_ids >= 0) & (train_ids < NUM_CLASSES)
    out[ok] = ids[train_ids[ok]]
    return out


def class_colors() -> dict[int, tuple[int, int, int]]:
    """A fixed, well-separated RGB colour per NYU40 id of the benchmark (0: grey)."""
    # Evenly spaced hues with alternating lightness keep neighbours in the list distinct.
    colors: dict[int, tuple[int, int, int]] = {0: (128, 128, 128), CEILING_ID: (200, 200, 200)}
    for k, nyu in enumerate(SCANNET20_IDS):
        hue = (k * 0.618033988749895) % 1.0
        light = 0.45 if k % 2 else 0.62
        colors[nyu] = _hls_to_rgb(hue, light, 0.75)
    return colors


def _hls_to_rgb(h: float, light: float, s: float) -> tuple[int, int, int]:
    r, g, b = colorsys.hls_to_rgb(h, light, s)
    return (round(r * 255), round(g * 255), round(b * 255))
