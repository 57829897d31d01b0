"""Every Rerun entity path, timeline and MCAP topic the runtime writes, in one place.

Rerun: the world is +z up, metres; the camera follows the pose stage. Timings live under
`perf/` only, so `rerun rrd compare` of two runs can leave that subtree out (wall-clock
numbers always differ).

MCAP: Foxglove's well-known schemas for what a viewer shows (frame ids `world` and
`camera`), plus one exact-tensor topic per stage output (`tensor_topic`): stage k's
input is stage k-1's output topic, the capture stage's input is the source itself, so
any stage can be re-run from a recording.
"""

from __future__ import annotations

from pathlib import Path

APP_ID = "eprecon"

# -- Rerun timelines
TIMELINE_FRAME = "frame"
TIMELINE_FRAGMENT = "fragment"
TIMELINE_STEP = "step"  # training runs: the optimizer step

# -- Rerun entities
WORLD = "world"
CAMERA = "world/camera"  # Transform3D (world_from_cam) + Pinhole
CAMERA_IMAGE = "world/camera/image"  # Image (jpeg-compressed RGB)
# LineStrips3D: the posed camera centres so far (Rerun only: the MCAP's /tf has the poses).
CAMERA_PATH = "world/camera_path"
FBV = "world/fbv"  # Boxes3D: the current fragment bounding volume
VOXELS = "world/voxels"  # Points3D per named voxel set: world/voxels/<name>
MESH = "world/mesh"  # Mesh3D: the scene mesh so far
BOXES = "world/instances"  # Boxes3D: instance boxes, one colour per instance id
ID_CHANGES = "instances/id_changes"  # TextLog: the instance ids each fragment merged or split
PERF = "perf"  # Scalars: perf/<stage>/<what>
SUMMARY = "summary"  # TextDocument per summary: summary/<name>
TRAINING = "training"  # Scalars of a training run: training/<log>/<column>

# Logged, but hidden in the default blueprint's 3D view (the viewer toggles them on):
# voxels as large points, the FBV and the instance boxes would cover the mesh.
HIDDEN_IN_3D = (VOXELS, FBV, BOXES)


def voxel_entity(name: str) -> str:
    """The entity of a named voxel set (e.g. "depth_prior", "occupancy")."""
    return f"{VOXELS}/{_clean(name)}"


def perf_entity(stage: str, what: str = "process_ms") -> str:
    """The entity of one stage's timing series."""
    return f"{PERF}/{_clean(stage)}/{_clean(what)}"


def summary_entity(name: str) -> str:
    return f"{SUMMARY}/{_clean(name)}"


def training_entity(log: str, column: str) -> str:
    """The entity of one column of a training log ("train" or "val")."""
    return f"{TRAINING}/{_clean(log)}/{_clean(column)}"


# -- MCAP: Foxglove frames and topics
FOXGLOVE_WORLD_FRAME = "world"
FOXGLOVE_CAMERA_FRAME = "camera"
TOPIC_IMAGE = "/camera/image"  # foxglove.CompressedImage (jpeg)
TOPIC_CALIBRATION = "/camera/calibration"  # foxglove.CameraCalibration
TOPIC_TF = "/tf"  # foxglove.FrameTransform world -> camera
TOPIC_FBV = "/scene/fbv"  # foxglove.SceneUpdate (one cube)
TOPIC_MESH = "/scene/mesh"  # foxglove.SceneUpdate (triangle list)
TOPIC_BOXES = "/scene/instances"  # foxglove.SceneUpdate (cubes)
TOPIC_VOXELS = "/voxels"  # foxglove.PointCloud per named voxel set: /voxels/<name>
TOPIC_TENSORS = "/eprecon"  # eprecon.TensorSet: /eprecon/<stage>/out (or /hashes)

# Protobuf names of the exact-tensor messages (built at runtime, see mcap_sink).
TENSOR_PACKAGE = "eprecon"
TENSOR_MESSAGE = "eprecon.Tensor"
TENSOR_SET_MESSAGE = "eprecon.TensorSet"


def voxel_topic(name: str) -> str:
    return f"{TOPIC_VOXELS}/{_clean(name)}"


def tensor_topic(stage: str) -> str:
    """The exact-tensor topic of a stage's outputs (e.g. "/eprecon/capture/out")."""
    return f"{TOPIC_TENSORS}/{_clean(stage)}/out"


def hash_topic(stage: str) -> str:
    """The topic of a stage's tensor hashes in a review recording (e.g.
    "/eprecon/capture/hashes": names, dtypes, shapes and SHA-256s, no data)."""
    return f"{TOPIC_TENSORS}/{_clean(stage)}/hashes"


def _clean(name: str) -> str:
    """A path component: no slashes or spaces, which would nest or break paths."""
    text = str(name).strip().replace("/", "_").replace(" ", "_")
    if not text:
        raise ValueError("an entity/topic name must not be empty")
    return text


# -- files: a long run's .rrd is written in parts (`RerunSink.next_part`)

def part_path(first: str | Path, part: int) -> Path:
    """The file of part `part` of the recording whose part 0 is `first`:
    `recording.rrd` -> `recording.part1.rrd`, `recording.part2.rrd`, ..."""
    if part < 0:
        raise ValueError(f"a part number is >= 0, got {part}")
    first = Path(first)
    return first if part == 0 else first.with_name(f"{first.stem}.part{part}{first.suffix}")


def recording_parts(first: str | Path) -> list[Path]:
    """The parts on disk of the recording whose part 0 is `first`, in order: `first`
    and each `part_path(first, k)` that exists for k = 1, 2, ... up to the first missing
    one; [] when `first` does not exist."""
    first = Path(first)
    if not first.is_file():
        return []
    parts = [first]
    while part_path(first, len(parts)).is_file():
        parts.append(part_path(first, len(parts)))
    return parts
