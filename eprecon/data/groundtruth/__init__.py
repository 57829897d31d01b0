"""Training ground truth: keyframes, fragments with their FBVs, and full-scene volumes.

For every scene folder: the keyframes (`eprecon.data.keyframes`), fragments of 9 of
them with their fragment bounding volumes, and TSDF / observed / semantic / instance
volumes of the whole scene at each level (16 / 8 / 4 cm) on a grid aligned with every
FBV, so a fragment's targets are an integer crop (`fragment_targets`). Generated scenes
use their exact signed distance; other scenes (ScanNet) fuse depth and vote labels from
the annotated mesh. See `build` for the method and `store` for the files.

    from eprecon.data.groundtruth import make_ground_truth, load_scene_gt, fragment_targets
    make_ground_truth("data/synthetic")                     # writes SCENE/gt/, splits.json
    gt = load_scene_gt("data/synthetic/scene0000_00")
    targets = fragment_targets(gt, fragment_index=0, level=2)  # 96^3 at 4 cm
"""

from __future__ import annotations

from eprecon.data.groundtruth.build import (
    build_scene_gt,
    exact_sdf_levels,
    scan_sequence,
    scene_grid,
)
from eprecon.data.groundtruth.config import GroundTruthConfig, level_file_name
from eprecon.data.groundtruth.dataset import (
    GroundTruthRun,
    find_scenes,
    make_ground_truth,
    make_scene_gt,
    make_splits,
    scene_group,
)
from eprecon.data.groundtruth.mesh_labels import (
    fill_band_labels,
    find_label_files,
    read_vertex_labels,
    vote_voxel_labels,
)
from eprecon.data.groundtruth.result import (
    FragmentGT,
    LevelGT,
    SceneGT,
    crop,
    fragment_targets,
)
from eprecon.data.groundtruth.store import gt_is_complete, load_scene_gt, write_scene_gt

__all__ = [
    "FragmentGT",
    "GroundTruthConfig",
    "GroundTruthRun",
    "LevelGT",
    "SceneGT",
    "build_scene_gt",
    "crop",
    "exact_sdf_levels",
    "fill_band_labels",
    "find_label_files",
    "find_scenes",
    "fragment_targets",
    "gt_is_complete",
    "level_file_name",
    "load_scene_gt",
    "make_ground_truth",
    "make_scene_gt",
    "make_splits",
    "read_vertex_labels",
    "scan_sequence",
    "scene_grid",
    "scene_group",
    "vote_voxel_labels",
    "write_scene_gt",
]
