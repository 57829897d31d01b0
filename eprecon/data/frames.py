"""The one frame type every reader produces, and the errors readers raise."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from eprecon.geometry.camera import Intrinsics


class DataError(ValueError):
    """Bad input data. `str(err)` is one line naming the file (and line) and the problem."""

    def __init__(self, path: object, problem: str, line: int | None = None) -> None:
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {problem}")
        self.path = str(path)
        self.line = line
        self.problem = problem

    def __reduce__(self):
        # Rebuild from the constructor's arguments so the error survives pickling, e.g.
        # from a worker process back to the parent.
        return (DataError, (self.path, self.problem, self.line))


@dataclass(frozen=True)
class Frame:
    """One image of a sequence with what is known about it.

    Attributes:
        index: position in the sequence, 0-based, after skipped frames are dropped.
        timestamp_s: capture time, seconds (frame index / fps where the data has none).
        image: (H, W, 3) uint8 RGB.
        intrinsics: of `image`.
        world_from_cam: (4, 4) float64 rigid pose, metres, OpenCV axes; None when the
            sequence has no poses (the pose stage estimates them).
        depth_m: (Hd, Wd) float32 metres, 0 = no measurement; None when absent.
        depth_intrinsics: of `depth_m` (its resolution may differ from the image's).
        semantic: (Hd, Wd) uint16 NYU40 ids, 0 = unlabelled; None when absent.
        instance: (Hd, Wd) int32 instance ids, 0 = none; None when absent.
        source: where the frame came from (a file path), for error messages.
    """

    index: int
    timestamp_s: float
    image: np.ndarray
    intrinsics: Intrinsics
    world_from_cam: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    depth_intrinsics: Intrinsics | None = None
    semantic: np.ndarray | None = None
    instance: np.ndarray | None = None
    source: str = ""
    extras: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        img = self.image
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise DataError(self.source or "frame", f"image must be (H, W, 3) uint8, got "
                            f"{img.shape} {img.dtype}")
        if (img.shape[1], img.shape[0]) != (self.intrinsics.width, self.intrinsics.height):
            raise DataError(self.source or "frame", f"image is {img.shape[1]}x{img.shape[0]} "
                            f"but intrinsics are for {self.intrinsics.width}x"
                            f"{self.intrinsics.height}")
        if self.world_from_cam is not None and self.world_from_cam.shape != (4, 4):
            raise DataError(self.source or "frame", "world_from_cam must be 4x4")
        k = self.depth_intrinsics or self.intrinsics
        for name in ("depth_m", "semantic", "instance"):
            arr = getattr(self, name)
            if arr is not None and arr.shape != (k.height, k.width):
                raise DataError(self.source or "frame", f"{name} is {arr.shape[::-1]} but "
                                f"the depth intrinsics are for {k.width}x{k.height}")


def on_colour_grid(image: np.ndarray, colour: Intrinsics | None, depth: Intrinsics | None,
                   size: tuple[int, int]) -> np.ndarray:
    """A depth-camera image (depth or labels) on the colour camera's pixel grid, resized
    to `size` = (h, w), nearest neighbour, 0 outside it.

    Where the depth camera's intrinsics differ from the colour camera's (ScanNet's
    640 x 480 depth beside 1296 x 968 colour), each target pixel's ray is looked up in the
    image through both matrices (the two cameras taken as co-located, as ScanNet's tools
    do); without both intrinsics the image is resized as it is.

    Args:
        image: (Hd, Wd) array (any dtype); colour, depth: the two cameras' intrinsics.
    Returns:
        (h, w) array of `image`'s dtype.
    """
    # cv2 is imported where an image is resampled: `pipeline.run` imports this module at
    # its top.
    import cv2

    h, w = size
    if colour is None or depth is None:
        return cv2.resize(image, (w, h), interpolation=cv2.INTER_NEAREST)
    k = colour.resized(w, h)
    dk = depth.resized(image.shape[1], image.shape[0])  # the file's own size
    # Target pixel -> normalised ray -> depth pixel, separable per axis.
    u = (np.arange(w) - k.cx) / k.fx * dk.fx + dk.cx
    v = (np.arange(h) - k.cy) / k.fy * dk.fy + dk.cy
    cols, rows = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    ok_c = (cols >= 0) & (cols < image.shape[1])
    ok_r = (rows >= 0) & (rows < image.shape[0])
    m = image[np.clip(rows, 0, image.shape[0] - 1)][:, np.clip(cols, 0, image.shape[1] - 1)]
    m[~ok_r] = 0
    m[:, ~ok_c] = 0
    return m
