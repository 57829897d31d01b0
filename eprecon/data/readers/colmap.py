"""COLMAP sparse models (`sparse/0/cameras.bin|txt`, `images.bin|txt`) with their images.

Read through `pycolmap.Reconstruction`. Frames are the model's registered images in
natural name order; unregistered ones are skipped and counted. Poses are COLMAP's
`cam_from_world` inverted; COLMAP's camera axes are OpenCV's.

Scale: unknown. Structure from motion fixes the world only up to a similarity, so poses
are in arbitrary units (`metric_scale` is False) and gravity is unknown (`up_axis`
"unknown"). Rescale them (e.g. against depth or a known length) before metric use.

Cameras: SIMPLE_PINHOLE and PINHOLE are used as they are; SIMPLE_RADIAL, RADIAL and
OPENCV are undistorted on reading (OpenCV remap to a pinhole camera with the same focal
lengths, principal point and size, so edge pixels whose source lies outside the image come
out black). Other models (fisheye, FOV, ...) are rejected: run `colmap image_undistorter`
first. COLMAP puts the pixel origin at the top-left image corner, OpenCV (and eprecon) at
the top-left pixel's centre, so principal points are shifted by -0.5 px.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from eprecon.data.frames import DataError
from eprecon.data.readers.common import (
    FrameRecord,
    SequenceReader,
    natural_key,
    read_rgb,
    validated_pose,
)
from eprecon.geometry.camera import Intrinsics

SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


def colmap_camera(model: str, width: int, height: int, params: np.ndarray
                  ) -> tuple[Intrinsics, np.ndarray] | None:
    """A COLMAP camera as eprecon intrinsics plus OpenCV distortion.

    Args:
        model: COLMAP model name; params: its parameter vector (COLMAP pixel convention).
    Returns:
        (intrinsics in eprecon's pixel convention, (4,) float64 (k1, k2, p1, p2)), or None
        for an unsupported model.
    """
    p = [float(v) for v in params]
    dist = np.zeros(4)
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif model == "PINHOLE":
        fx, fy, cx, cy = p[:4]
    elif model == "SIMPLE_RADIAL":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist[0] = p[3]
    elif model == "RADIAL":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist[:2] = p[3:5]
    elif model == "OPENCV":
        fx, fy, cx, cy = p[:4]
        dist[:] = p[4:8]
    else:
        return None
    return Intrinsics(fx, fy, cx - 0.5, cy - 0.5, int(width), int(height)), dist


def find_colmap_model(path: Path) -> Path | None:
    """The folder holding cameras.bin/txt: `path` itself, `path/sparse/0` or `path/sparse`."""
    for folder in (path, path / "sparse" / "0", path / "sparse"):
        if (folder / "cameras.bin").is_file() or (folder / "cameras.txt").is_file():
            return folder
    return None


def looks_like_colmap(path: Path) -> bool:
    return path.is_dir() and find_colmap_model(path) is not None


def _model_file(model: Path, stem: str) -> Path:
    binary = model / f"{stem}.bin"
    return binary if binary.is_file() else model / f"{stem}.txt"


class ColmapReader(SequenceReader):
    """A COLMAP sparse model and its images (see the module docstring).

    Args:
        path: the project folder (with `sparse/0/` and `images/`) or the model folder.
        images_dir: where the images are (default: `images/` beside `sparse/`).
        fps: nominal frame rate for timestamps (COLMAP stores none): index / fps.
    """

    format_name = "colmap"

    def __init__(self, path: str | Path, *, images_dir: str | Path | None = None,
                 stride: int = 1, max_frames: int | None = None, load_depth: bool = True,
                 load_labels: bool = True, fps: float = 30.0,
                 up_axis: str | None = None) -> None:
        # Imported here: pycolmap is slow to import and only this reader needs it.
        import pycolmap

        super().__init__(path, stride=stride, max_frames=max_frames, load_depth=load_depth,
                         load_labels=load_labels, up_axis=up_axis)
        model = find_colmap_model(self.path)
        if model is None:
            raise DataError(self.path, "missing COLMAP model: no cameras.bin/txt here or in "
                                       "sparse/0/ or sparse/")
        for stem in ("images", "cameras"):
            if not _model_file(model, stem).is_file():
                raise DataError(model, f"missing {stem}.bin/txt")
        self.model_path = model
        self.metric_scale = False
        self.fps = float(fps)
        self._set_up_axis("unknown")
        self._notes.append("metric scale unknown (structure from motion)")

        if images_dir is not None:
            image_root = Path(images_dir)
        else:
            candidates = [self.path / "images", model.parent / "images",
                          model.parent.parent / "images"]
            image_root = next((c for c in candidates if c.is_dir()), candidates[0])
        if not image_root.is_dir():
            raise DataError(image_root, "missing images folder (pass images_dir=)")
        self.images_dir = image_root

        try:
            rec = pycolmap.Reconstruction(str(model))
        except Exception as err:  # pycolmap raises bare RuntimeErrors / ValueErrors
            raise DataError(model, f"pycolmap cannot read the model: {err}") from err

        cameras_file = _model_file(model, "cameras")
        self._cameras: dict[int, tuple[Intrinsics, np.ndarray]] = {}
        for cam_id, cam in rec.cameras.items():
            converted = colmap_camera(cam.model_name, cam.width, cam.height,
                                      np.asarray(cam.params))
            if converted is None:
                raise DataError(cameras_file, f"camera {cam_id} uses the {cam.model_name} "
                                              f"model; supported: {', '.join(SUPPORTED_MODELS)}"
                                              f" (run `colmap image_undistorter` first)")
            self._cameras[int(cam_id)] = converted
        self._maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}

        images = sorted(rec.images.values(), key=lambda im: natural_key(im.name))
        if not images:
            raise DataError(_model_file(model, "images"), "the model has no images")
        images_file = _model_file(model, "images")
        records = []
        for i, im in enumerate(self._select(images)):
            if not im.has_pose:
                self._open_skips.add("not registered in the model", im.name)
                continue
            file = image_root / im.name
            if not file.is_file():
                raise DataError(file, f"image {im.name!r} of the model is missing")
            cam_from_world = np.eye(4)
            cam_from_world[:3] = np.asarray(im.cam_from_world().matrix())
            world_from_cam = np.eye(4)
            world_from_cam[:3, :3] = cam_from_world[:3, :3].T
            world_from_cam[:3, 3] = -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]
            records.append(FrameRecord(
                frame_id=i * stride, timestamp_s=i * stride / self.fps, color=file,
                world_from_cam=validated_pose(world_from_cam, images_file, None),
                intrinsics=self._cameras[int(im.camera_id)][0],
                camera_key=int(im.camera_id),
            ))
        if not records:
            raise DataError(images_file, "no registered images")
        self.intrinsics = records[0].intrinsics
        self._set_records(records)

    def _color(self, record: FrameRecord) -> np.ndarray | None:
        image = read_rgb(record.color)
        if image is None or record.camera_key is None:
            return image
        k, dist = self._cameras[record.camera_key]
        if not dist.any() or (image.shape[1], image.shape[0]) != (k.width, k.height):
            return image
        if record.camera_key not in self._maps:
            kmat = np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
            self._maps[record.camera_key] = cv2.initUndistortRectifyMap(
                kmat, dist, None, kmat, (k.width, k.height), cv2.CV_32FC1)
        map_x, map_y = self._maps[record.camera_key]
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
