"""Pose: every frame gets a metric, +z-up camera-to-world pose (or None when it has none).

    make_pose_stage(capture, poses=None, scale=None, camera_height_m=1.5, recorder=None)

Given poses (`GivenPoseStage`): the dataset's own, or a pose file in any format
`eprecon.data.readers.poses.load_poses` reads (one 4x4 per line, a ScanNet pose folder,
a Redwood `.log`, a TUM trajectory, a COLMAP model, a dataset folder). Source frame k's
pose is the file's pose k (`FrameMsg.source_id`), or a TUM trajectory's at the frame's
time. The world is turned so that the source's known up axis is +z and scaled by
`--scale` when given.

No poses (`SfmPoseStage`): pycolmap incremental structure from motion, streaming
(`pipeline.stages.sfm.IncrementalSfm`): gravity and the floor from the map, the scale
from the cameras' height above the floor (`camera_height_m`) unless `scale` is given.
Poses are emitted once and never revised (later stages have already used them).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eprecon.data.frames import DataError
from eprecon.data.readers import z_up_from_axis
from eprecon.data.readers.poses import PoseTrack, load_poses
from eprecon.geometry.floor import level_camera_up
from pipeline.graph import Stage
from pipeline.messages import FrameMsg
from pipeline.record.tee import Recorder
from pipeline.stages.sfm import IncrementalSfm, SfmConfig

# --------------------------------------------------------------------------- summary


@dataclass(frozen=True)
class PoseSummary:
    """How the run got its poses.

    Attributes:
        method: "dataset", "file" or "sfm".
        source: the pose file, the dataset, or "pycolmap".
        frames: frames seen; posed: frames emitted with a pose.
        unposed: reason -> frames emitted without one.
        scale: metres per unit of the poses' source (1 for metric data).
        scale_from: where `scale` came from ("metric source", "--scale",
            "camera height 1.5 m above the floor plane", ...).
        up_from: how +z was made up ("source up axis +y", "floor plane", "unknown", ...).
        notes: anything else worth knowing.
    """

    method: str
    source: str
    frames: int
    posed: int
    unposed: dict[str, int]
    scale: float
    scale_from: str
    up_from: str
    notes: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, str]:
        return {"method": self.method, "source": self.source, "frames": str(self.frames),
                "posed": str(self.posed),
                "unposed": ", ".join(f"{n} {r}" for r, n in sorted(self.unposed.items()))
                or "0", "scale": f"{self.scale:.6g}", "scale_from": self.scale_from,
                "up_from": self.up_from, "notes": "; ".join(self.notes)}

    def __str__(self) -> str:
        return (f"poses from {self.method} ({self.source}): {self.posed}/{self.frames} "
                f"frames posed; scale {self.scale:.4g} ({self.scale_from}); up: "
                f"{self.up_from}" + "".join(f"; {n}" for n in self.notes))


# --------------------------------------------------------------------------- given poses


class GivenPoseStage(Stage):
    """Poses from the frames themselves (the dataset's) or from a `PoseTrack`.

    Args:
        track: external poses; None uses each frame's own `world_from_cam`.
        up_from_world: (4, 4) rotation applied to every pose (the source's up -> +z).
        scale: metres per pose unit (applied to translations); None: 1.
        z_up: whether the output world has +z up (the source's up axis is known).
        method, source, up_from, scale_from: what the summary says.
        recorder: logs every frame (image, camera, pose), and the summary ("pose") at
            end of stream.
    """

    name = "pose"

    def __init__(self, track: PoseTrack | None = None, *, up_from_world: np.ndarray | None = None,
                 scale: float | None = None, z_up: bool = False, method: str = "dataset",
                 source: str = "",
                 up_from: str = "unknown", scale_from: str = "metric source",
                 recorder: Recorder | None = None) -> None:
        if scale is not None and not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be positive, got {scale}")
        self.track = track
        self.up_from_world = np.eye(4) if up_from_world is None else np.asarray(up_from_world)
        self.scale = 1.0 if scale is None else float(scale)
        self.recorder = recorder
        self.z_up = z_up
        self._meta = (method, source, up_from, scale_from)
        self._frames = 0
        self._posed = 0
        self._unposed: Counter = Counter()

    def process(self, msg: FrameMsg) -> list[FrameMsg]:
        self._frames += 1
        if self.track is not None:
            pose = self.track.pose_for(msg.source_id, msg.timestamp_s)
            reason = "no pose in the pose file"
        else:
            pose = msg.world_from_cam
            reason = "no pose in the dataset"
        if pose is not None:
            pose = np.array(pose, dtype=np.float64)
            pose[:3, 3] *= self.scale
            pose = self.up_from_world @ pose
            self._posed += 1
        else:
            self._unposed[reason] += 1
        out = msg.with_pose(pose)
        if self.recorder is not None:
            self.recorder.log_frame(out)
        return [out]

    def finish(self) -> list[FrameMsg]:
        if self.recorder is not None:
            self.recorder.log_summary("pose", self.summary().as_dict())
        return []

    def summary(self) -> PoseSummary:
        method, source, up_from, scale_from = self._meta
        return PoseSummary(method, source, self._frames, self._posed, dict(self._unposed),
                           self.scale, scale_from, up_from)


# --------------------------------------------------------------------------- SfM


class SfmPoseStage(Stage):
    """Poses by incremental structure from motion (`IncrementalSfm`).

    At end of stream the summary goes to the recorder ("pose"); raises `DataError` when
    no map could be built at all.
    """

    name = "pose"

    def __init__(self, sfm: IncrementalSfm | None = None, *, recorder: Recorder | None = None,
                 source: str = "") -> None:
        self.sfm = sfm or IncrementalSfm()
        self.recorder = recorder
        self.source = source
        self.z_up = True
        self._frames = 0

    def _out(self, frames: list[FrameMsg]) -> list[FrameMsg]:
        if self.recorder is not None:
            for f in frames:
                self.recorder.log_frame(f)
        return frames

    def process(self, msg: FrameMsg) -> list[FrameMsg]:
        self._frames += 1
        return self._out(self.sfm.add(msg))

    def finish(self) -> list[FrameMsg]:
        out = self._out(self.sfm.finish())
        if self.recorder is not None:
            self.recorder.log_summary("pose", self.summary().as_dict())
        if not self.sfm.bootstrapped:
            raise DataError(self.source or "input",
                            f"structure from motion could not build a map from "
                            f"{self._frames} frames (too little texture or camera motion); "
                            f"pass --poses")
        return out

    def summary(self) -> PoseSummary:
        s = self.sfm
        notes = [*s.notes, f"{s.refinements} refinements"
                 + (f" ({s.rejected_refinements} rejected)" if s.rejected_refinements else "")]
        if s.focal_px is not None:
            notes.append(f"focal length refined to {s.focal_px:.1f} px")
        return PoseSummary("sfm", "pycolmap", self._frames, s.posed, dict(s.unposed),
                           s._sim_s, s.scale_from or "none yet", s.up_from or "none yet",
                           tuple(notes))

    def close(self) -> None:
        self.sfm.close()


# --------------------------------------------------------------------------- factory


def make_pose_stage(capture: object, *, poses: str | Path | None = None,
                    scale: float | None = None, camera_height_m: float = 1.5,
                    sfm_config: SfmConfig | None = None, recorder: Recorder | None = None,
                    work_dir: str | Path | None = None) -> GivenPoseStage | SfmPoseStage:
    """The pose stage for a capture stage: a pose file, else the source's poses, else SfM.

    Args:
        capture: the `CaptureStage` (its `has_poses`, `up_axis`, `z_up_from_world`,
            `metric_scale`, `frames_listed`, `intrinsics_guessed`, `source` are used).
        poses: a pose file or folder (`load_poses`), or None.
        scale: metres per pose unit (`--scale`); for SfM it replaces the camera height.
        camera_height_m: SfM: the cameras' median height above the floor.
    """
    source = str(getattr(capture, "source", ""))
    if poses is not None:
        track = load_poses(poses, getattr(capture, "frames_listed", None))
        up_axis, up_from = track.up_axis, _up_text(track.up_axis)
        if up_axis == "unknown":
            up_axis, up_from = _level_axis(track)
        return GivenPoseStage(
            track, up_from_world=z_up_from_axis(up_axis), scale=scale,
            z_up=up_axis != "unknown", method="file",
            source=f"{track.source} ({track.format})", up_from=up_from,
            scale_from="--scale" if scale is not None
            else ("metric source" if track.metric else "none (units of the pose file)"),
            recorder=recorder)
    if getattr(capture, "has_poses", False):
        up_axis = str(getattr(capture, "up_axis", "unknown"))
        metric = bool(getattr(capture, "metric_scale", True))
        return GivenPoseStage(
            None, up_from_world=z_up_from_axis(up_axis), scale=scale,
            z_up=up_axis != "unknown", method="dataset",
            source=source, up_from=_up_text(up_axis),
            scale_from="--scale" if scale is not None
            else ("metric source" if metric else "none (units of the source)"),
            recorder=recorder)
    sfm = IncrementalSfm(sfm_config, camera_height_m=camera_height_m, scale=scale,
                         refine_focal=bool(getattr(capture, "intrinsics_guessed", False)),
                         work_dir=work_dir)
    return SfmPoseStage(sfm, recorder=recorder, source=source)


def _level_axis(track: PoseTrack) -> tuple[str, str]:
    """The up axis of a pose file that does not say it, from its cameras' roll
    (`level_camera_up`): a world axis when the estimate lies within 10 deg of one and the
    cameras turned enough to pin it down, else "unknown"; and the summary's words."""
    poses = None if track.poses is None else np.asarray(track.poses)[np.asarray(track.ok)]
    if poses is None or len(poses) < 2:
        return "unknown", _up_text("unknown")
    level = level_camera_up(poses)
    if level.axis is None or not level.reliable:
        why = (f"{level.off_axis_deg:.0f} deg from the nearest axis" if level.reliable
               else "the cameras did not turn enough, or rolled")
        return "unknown", f"unknown (poses used as given; level cameras: {why})"
    return level.axis, (f"level cameras: {level.axis} ({level.off_axis_deg:.1f} deg off the "
                        f"axis)")


def _up_text(up_axis: str) -> str:
    return "unknown (poses used as given)" if up_axis == "unknown" else \
        f"source up axis {up_axis}"


__all__ = [
    "GivenPoseStage",
    "PoseSummary",
    "SfmPoseStage",
    "make_pose_stage",
]
