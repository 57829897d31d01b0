"""The whole evaluation of a prediction against a scene in ScanNet's layout.

Prediction (what `eprecon run` writes), a folder holding:
- `mesh.ply`: the mesh in the world frame of the input poses, metres, with vertex
  properties `label` (NYU40 id, 0 = none) and `instance` (0 = none);
- `instances.json`: a list of `{"id": int >= 1, "label": NYU40 id, "score": float}`, one
  per instance id used in the mesh (unused entries are allowed).

Ground truth, a scene folder in ScanNet's layout: `*_vh_clean_2.labels.ply` (mesh and
per-vertex NYU40 labels), `*.aggregation.json` + `*_vh_clean_2.0.010000.segs.json`
(vertex -> segment -> object; instance = objectId + 1 on vertices whose label is a
thing class, 0 elsewhere), depth images, poses and intrinsics (frames whose pose is
-inf are skipped).

Protocols. Geometry always follows Atlas / NeuralRecon; the labels follow one of two
protocols, `EvalConfig.protocol`, named in metrics.json:

- `benchmark` (the default): the ScanNet benchmark's. Every vertex of the ground-truth
  `_vh_clean_2` mesh is scored, seen or not.
- `seen`: what the walk could have seen. A ground-truth vertex is seen when, at some
  ground-truth camera, it projects inside the depth image, lies in front of the camera
  no farther than `seen_max_depth_m` (10 m: farther than any wall of a room; a camera
  has no range of its own, so the bound only keeps the test finite) and within
  `visibility_tolerance_m` (5 cm) of the ground-truth mesh's own rendered depth at that
  pixel (not hidden behind another surface). Only seen vertices are scored, for the
  ground truth and the prediction alike: the prediction is transferred onto ground-truth
  vertices, so its masks are cut to the same vertices. On a walk that sees the whole
  room the two protocols agree; on a partial walk `seen` does not count the part no
  camera saw, which no method could reconstruct.

1. Geometry visibility (Atlas / NeuralRecon). Both meshes are rendered to depth at every
   ground-truth camera (`frame_stride` to thin them) at the depth images' resolution. A
   surface point counts as seen when some camera sees it within `max_depth_m` (3 m) and
   its depth matches that camera's rendering of its own mesh within
   `visibility_tolerance_m` (5 cm) (`eprecon.eval.geometry.visible_points`). The 3 m
   limit is the published protocol's (the depth range Atlas and NeuralRecon fuse and
   trim at), kept so that F-scores compare with theirs. For the prediction this is what
   Atlas's re-fusion of the rendered depth keeps, without the 4 cm re-meshing; for the
   ground truth it removes what no camera saw within 3 m.
2. Geometry. Both surfaces are sampled and thinned to one point per 2 cm voxel
   (`sample_surface`), the unseen points dropped; Acc, Comp, precision / recall at 5 cm
   and F-score (`surface_metrics`). Depth metrics compare the predicted mesh's rendering
   with the sensor depth of every frame (`eprecon.eval.depth`).
3. Labels. Every ground-truth vertex takes the label and instance of the nearest
   predicted vertex (`eprecon.eval.transfer`), as the benchmark export does; the
   protocol's vertices are scored by `eprecon.eval.semantic` (IoU, mIoU: the benchmark's
   rules), `eprecon.eval.instance` (AP, AP50, AP25: the benchmark's rules) and
   `eprecon.eval.panoptic` (PQ, SQ, RQ: segments matched per class at IoU > 0.5, wall
   and floor one segment each, on the same vertices).

Several scenes: geometry and depth metrics are averaged over scenes (as Atlas reports
them); mIoU, AP and PQ are pooled over scenes (one confusion matrix, one
precision-recall curve per class, one TP/FP/FN count per class), as the ScanNet and COCO
benchmarks compute them.

Units in the result: acc_cm / comp_cm in cm; precision, recall, fscore, ap, ap50, ap25,
depth delta and completeness fractions in [0, 1]; miou, iou_per_class, pq, sq, rq (and
their things / stuff parts) in percent, as the paper writes them; depth errors in
metres (abs_rel, delta unitless).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, get_args

import numpy as np

from eprecon.data.annotations import MeshLabelFiles, find_label_files, read_labelled_mesh
from eprecon.data.frames import DataError
from eprecon.data.labels import THING_IDS
from eprecon.data.readers import open_sequence
from eprecon.eval.depth import DEPTH_KEYS, DepthAccumulator
from eprecon.eval.geometry import sample_surface, surface_metrics, visible_points
from eprecon.eval.instance import (
    DEFAULT_MIN_REGION_VERTICES,
    InstanceSceneStats,
    instance_metrics,
    instance_scene_stats,
)
from eprecon.eval.panoptic import PanopticStats, panoptic_metrics, panoptic_scene_stats
from eprecon.eval.raycast import MeshRaycaster
from eprecon.eval.semantic import confusion_matrix, semantic_metrics
from eprecon.eval.transfer import mesh_vertex_normals, nearest_vertex
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.ply import PlyError, read_ply, write_ply

METRICS_VERSION = 2
Protocol = Literal["benchmark", "seen"]
PROTOCOLS: dict[str, str] = {
    "benchmark": "ScanNet benchmark: labels scored on every ground-truth vertex; "
                 "geometry Atlas / NeuralRecon (3 m)",
    "seen": "seen: labels scored on the ground-truth vertices a camera saw (up to 10 m, "
            "not occluded); geometry Atlas / NeuralRecon (3 m)",
}
# The keys every result row has (besides per-class tables and counts).
SUMMARY_KEYS = ("acc_cm", "comp_cm", "precision", "recall", "fscore", *DEPTH_KEYS[:5],
                "miou", "ap", "ap50", "ap25", "pq", "sq", "rq", "pq_things", "sq_things",
                "rq_things", "pq_stuff", "sq_stuff", "rq_stuff")
GEOMETRY_KEYS = ("acc_cm", "comp_cm", "precision", "recall", "fscore", *DEPTH_KEYS)


class EvalInputError(ValueError):
    """A prediction or ground-truth folder is incomplete or malformed. `str(err)` is one
    line naming the file."""


@dataclass(frozen=True)
class EvalConfig:
    """Settings of the protocol (the paper's values by default).

    Attributes:
        threshold_m: precision / recall distance (5 cm).
        spacing_m: surface sampling and down-sampling voxel (2 cm).
        max_depth_m: farthest a camera sees for the geometry's trimming (3 m, Atlas /
            NeuralRecon).
        visibility_tolerance_m: how far a point may lie from the rendered depth and still
            count as seen (5 cm).
        protocol: which ground-truth vertices the labels are scored on: "benchmark"
            (all, the ScanNet benchmark's) or "seen" (those a camera saw; module
            docstring).
        seen_max_depth_m: farthest a camera sees for the `seen` protocol (10 m).
        frame_stride: use every n-th ground-truth frame (1 = all, the protocol).
        min_region_vertices: ground-truth instances with fewer seen vertices are not
            scored by AP (the benchmark's 100; see `eprecon.eval.instance` for why it
            suits generated meshes too).
        seed: of the surface samples.
        view_chunk: depth maps held at once for the visibility test.
    """

    threshold_m: float = 0.05
    spacing_m: float = 0.02
    max_depth_m: float = 3.0
    visibility_tolerance_m: float = 0.05
    protocol: Protocol = "benchmark"
    seen_max_depth_m: float = 10.0
    frame_stride: int = 1
    min_region_vertices: int = DEFAULT_MIN_REGION_VERTICES
    seed: int = 0
    view_chunk: int = 8

    def __post_init__(self) -> None:
        if self.protocol not in get_args(Protocol):
            raise ValueError(f"EvalConfig.protocol must be one of {get_args(Protocol)}, "
                             f"got {self.protocol!r}")
        for name in ("threshold_m", "spacing_m", "max_depth_m", "visibility_tolerance_m",
                     "seen_max_depth_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"EvalConfig.{name} must be positive, got {value}")
        if self.frame_stride < 1 or self.view_chunk < 1 or self.min_region_vertices < 0:
            raise ValueError("frame_stride and view_chunk must be >= 1, "
                             "min_region_vertices >= 0")


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Prediction:
    """A prediction folder's contents: `mesh` (labels and instances set) and
    `instances` {id: (NYU40 class, score)}."""

    path: Path
    mesh: Mesh
    instances: dict[int, tuple[int, float]]


def save_prediction(pred_dir: str | Path, mesh: Mesh,
                    instances: dict[int, tuple[int, float]] | None = None) -> Path:
    """Write a prediction folder: `mesh.ply` (with `label` and `instance`) and
    `instances.json` ([{"id", "label", "score"}]), the format `load_prediction` reads.

    Args:
        mesh: world-frame mesh; labels / instances default to 0 where absent.
        instances: {id: (NYU40 class, score)}; None derives one entry per instance id in
            the mesh, with its majority vertex label and score 1.
    """


    folder = Path(pred_dir)
    folder.mkdir(parents=True, exist_ok=True)
    n = mesh.num_vertices
    labels = mesh.labels if mesh.labels is not None else np.zeros(n, np.uint16)
    inst = mesh.instances if mesh.instances is not None else np.zeros(n, np.int32)
    mesh = mesh.replace(labels=labels, instances=inst)
    if instances is None:
        instances = {}
        for i in np.unique(inst[inst > 0]):
            instances[int(i)] = (int(np.bincount(labels[inst == i]).argmax()), 1.0)
    write_ply(folder / "mesh.ply", mesh)
    entries = [{"id": int(i), "label": int(c), "score": float(sc)}
               for i, (c, sc) in sorted(instances.items())]
    tmp = folder / "instances.json.tmp"
    tmp.write_text(json.dumps(entries, indent=1))
    tmp.replace(folder / "instances.json")
    return folder


def load_prediction(pred_dir: str | Path) -> Prediction:
    """Read and check `mesh.ply` and `instances.json` (module docstring).

    Raises:
        EvalInputError: a missing or malformed file (the message names it).
    """

    folder = Path(pred_dir)
    if not folder.is_dir():
        raise EvalInputError(f"{folder}: prediction folder does not exist")
    mesh_path = folder / "mesh.ply"
    json_path = folder / "instances.json"
    if not mesh_path.is_file():
        raise EvalInputError(f"{mesh_path}: missing (the prediction's mesh)")
    try:
        mesh = read_ply(mesh_path)
    except PlyError as err:
        raise EvalInputError(str(err)) from None
    for prop, value in (("label", mesh.labels), ("instance", mesh.instances)):
        if value is None:
            raise EvalInputError(f"{mesh_path}: the vertices have no '{prop}' property")
    if not json_path.is_file():
        raise EvalInputError(f"{json_path}: missing (the prediction's instance list)")
    try:
        data = json.loads(json_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise EvalInputError(f"{json_path}: not valid JSON: {err}") from None
    if not isinstance(data, list):
        raise EvalInputError(f'{json_path}: expected a list of {{"id", "label", "score"}}, '
                             f"got {type(data).__name__}")
    instances: dict[int, tuple[int, float]] = {}
    for n, item in enumerate(data):
        where = f"{json_path}: entry {n}"
        if not isinstance(item, dict) or not {"id", "label", "score"} <= set(item):
            raise EvalInputError(f'{where}: expected an object with "id", "label" and '
                                 f'"score", got {str(item)[:60]}')
        iid, label, score = item["id"], item["label"], item["score"]
        if not _is_int(iid) or iid < 1:
            raise EvalInputError(f"{where}: id must be an integer >= 1, got {iid!r}")
        if not _is_int(label) or not 0 <= label < 65536:
            raise EvalInputError(f"{where}: label must be a NYU40 id (integer), got "
                                 f"{label!r}")
        if (isinstance(score, bool) or not isinstance(score, (int, float))
                or not math.isfinite(score)):
            raise EvalInputError(f"{where}: score must be a finite number, got {score!r}")
        if iid in instances:
            raise EvalInputError(f"{where}: id {iid} is listed twice")
        instances[int(iid)] = (int(label), float(score))
    used = np.unique(mesh.instances[mesh.instances != 0])
    if used.size and used.min() < 0:
        raise EvalInputError(f"{mesh_path}: negative instance id {int(used.min())}")
    unlisted = [int(i) for i in used if int(i) not in instances]
    if unlisted:
        raise EvalInputError(f"{json_path}: instance ids {unlisted[:5]} of mesh.ply are "
                             f"not listed")
    return Prediction(folder, mesh, instances)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def find_gt_files(scene_dir: str | Path) -> MeshLabelFiles:
    """`*_vh_clean_2.labels.ply`, `*.aggregation.json`, `*_vh_clean_2*.segs.json` of a
    scene (`eprecon.data.annotations.find_label_files`), all three required here.

    Raises:
        EvalInputError: the folder or one of the files is missing.
    """
    scene = Path(scene_dir)
    if not scene.is_dir():
        raise EvalInputError(f"{scene}: ground-truth scene folder does not exist")
    files = find_label_files(scene)
    name = scene.name
    for value, preferred, what in (
            (files.labels_ply, f"{name}_vh_clean_2.labels.ply", "the labelled ground-truth mesh"),
            (files.aggregation, f"{name}.aggregation.json", "the instance aggregation"),
            (files.segments, f"{name}_vh_clean_2.0.010000.segs.json", "the mesh segments")):
        if value is None:
            raise EvalInputError(f"{scene / preferred}: missing ({what})")
    return files


def read_gt_mesh(files: MeshLabelFiles) -> Mesh:
    """The labelled ground-truth mesh with `labels` (NYU40) and `instances` set, read as
    ground truth reads it (`eprecon.data.annotations.read_labelled_mesh`)."""
    try:
        return read_labelled_mesh(files, THING_IDS)
    except DataError as err:
        raise EvalInputError(str(err)) from None


def _open_frames(scene_dir: Path, config: EvalConfig):
    try:
        reader = open_sequence(scene_dir, format="scannet", stride=config.frame_stride,
                               load_depth=True, load_labels=False)
    except DataError as err:
        raise EvalInputError(str(err)) from None
    if len(reader) == 0 or reader.depth_intrinsics is None:
        raise EvalInputError(f"{scene_dir}: no frame with a valid pose and depth")
    return reader


@dataclass
class GroundTruth:
    """A scene's ground truth, with what its cameras saw.

    Attributes:
        name, path: the scene folder.
        mesh: the labelled mesh (`labels`, `instances` set).
        normals: (V, 3) vertex normals (for the transfer's tie-break).
        vertex_seen: (V,) bool, vertices seen by the cameras (up to
            `seen_max_depth_m`: the ones the `seen` protocol scores).
        points: (S, 3) surface samples; points_seen: (S,) bool.
        frames: number of cameras used.
    """

    name: str
    path: Path
    mesh: Mesh
    normals: np.ndarray
    vertex_seen: np.ndarray
    points: np.ndarray
    points_seen: np.ndarray
    frames: int


class _Visibility:
    """Accumulates `visible_points` over views, `chunk` depth maps at a time, testing
    only the points no earlier view saw."""

    def __init__(self, points: np.ndarray, config: EvalConfig, max_depth_m: float) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        self.seen = np.zeros(len(self.points), dtype=bool)
        self.config = config
        self.max_depth_m = max_depth_m
        self._depths: list[np.ndarray] = []
        self._ks: list[np.ndarray] = []
        self._poses: list[np.ndarray] = []

    def add(self, depth: np.ndarray, k: np.ndarray, pose: np.ndarray) -> None:
        self._depths.append(depth)
        self._ks.append(k)
        self._poses.append(pose)
        if len(self._depths) >= self.config.view_chunk:
            self.flush()

    def flush(self) -> None:
        if not self._depths:
            return
        todo = np.nonzero(~self.seen)[0]
        if todo.size:
            seen = visible_points(self.points[todo], np.stack(self._depths),
                                  np.stack(self._ks), np.stack(self._poses),
                                  max_depth_m=self.max_depth_m,
                                  tolerance_m=self.config.visibility_tolerance_m)
            self.seen[todo[seen]] = True
        self._depths, self._ks, self._poses = [], [], []


def load_ground_truth(scene_dir: str | Path, config: EvalConfig | None = None
                      ) -> GroundTruth:
    """Read a scene's annotations and find what its cameras saw (module docstring).

    Raises:
        EvalInputError: missing or malformed files, or no usable frame.
    """
    config = config or EvalConfig()
    scene = Path(scene_dir)
    files = find_gt_files(scene)
    mesh = read_gt_mesh(files)
    reader = _open_frames(scene, config)
    k_depth = reader.depth_intrinsics
    k = k_depth.matrix().numpy().astype(np.float64)
    # The same seed as the prediction's samples: identical meshes give identical points,
    # so a mesh scored against itself is exactly perfect.
    points = sample_surface(mesh, config.spacing_m, seed=config.seed)
    vis_points = _Visibility(points, config, config.max_depth_m)
    vis_vertices = _Visibility(mesh.vertices, config, config.seen_max_depth_m)
    caster = MeshRaycaster(mesh)
    poses = reader.poses
    for pose in poses:
        depth = caster.render_depth(k, pose, k_depth.height, k_depth.width)
        vis_points.add(depth, k, pose)
        vis_vertices.add(depth, k, pose)
    vis_points.flush()
    vis_vertices.flush()
    return GroundTruth(scene.name, scene, mesh, mesh_vertex_normals(mesh),
                       vis_vertices.seen, points, vis_points.seen, len(poses))


# --------------------------------------------------------------------------- evaluation


@dataclass
class SceneEvaluation:
    """One scene's result: `row` (flat metrics, per-class tables, counts) plus what
    pooling over scenes and the benchmark export need."""

    name: str
    row: dict
    confusion: np.ndarray
    instance_stats: InstanceSceneStats
    panoptic_stats: PanopticStats
    gt_labels: np.ndarray = field(repr=False)  # transferred, on every GT vertex
    gt_instances: np.ndarray = field(repr=False)
    instance_info: dict[int, tuple[int, float]] = field(default_factory=dict, repr=False)


def transfer_to_gt(pred: Prediction, gt: GroundTruth) -> tuple[np.ndarray, np.ndarray]:
    """(V,) predicted labels and instances on every ground-truth vertex (nearest predicted
    vertex; all 0 for a prediction without vertices)."""
    n = gt.mesh.num_vertices
    if pred.mesh.num_vertices == 0:
        return np.zeros(n, np.int64), np.zeros(n, np.int64)
    idx = nearest_vertex(pred.mesh.vertices, gt.mesh.vertices, mesh_vertex_normals(pred.mesh),
                         gt.normals)
    return (pred.mesh.labels.astype(np.int64)[idx],
            pred.mesh.instances.astype(np.int64)[idx])


def evaluate_prediction(pred: Prediction, gt: GroundTruth, config: EvalConfig | None = None
                        ) -> SceneEvaluation:
    """Score a loaded prediction against loaded ground truth (module docstring)."""
    config = config or EvalConfig()
    t0 = time.perf_counter()
    # Geometry: the prediction rendered at every camera gives its visibility and depth.
    reader = _open_frames(gt.path, config)
    pred_points = sample_surface(pred.mesh, config.spacing_m, seed=config.seed)
    vis = _Visibility(pred_points, config, config.max_depth_m)
    caster = MeshRaycaster(pred.mesh)
    depth_acc = DepthAccumulator()
    frames = 0
    for frame in reader:
        kd = frame.depth_intrinsics or frame.intrinsics
        k = kd.matrix().numpy().astype(np.float64)
        rendered = caster.render_depth(k, frame.world_from_cam, kd.height, kd.width)
        if frame.depth_m is not None:
            depth_acc.add(rendered, frame.depth_m)
        vis.add(rendered, k, frame.world_from_cam)
        frames += 1
    vis.flush()
    gt_points = gt.points[gt.points_seen]
    if gt_points.shape[0] == 0:
        raise EvalInputError(f"{gt.path}: the cameras see none of the ground-truth mesh "
                             f"(check the poses and the mesh's frame)")
    surface = surface_metrics(pred_points[vis.seen], gt_points, config.threshold_m)

    labels = evaluate_labels(pred, gt, config)
    row = {"scene": gt.name, "protocol": config.protocol, **surface.to_dict(),
           **depth_acc.result(), **labels.metrics}
    row["counts"] = {
        "frames": frames,
        "gt_vertices": int(gt.mesh.num_vertices),
        "gt_vertices_seen": int(gt.vertex_seen.sum()),
        "gt_vertices_scored": int(labels.scored.sum()),
        "gt_points_seen": int(gt_points.shape[0]),
        "pred_points": int(pred_points.shape[0]),
        "pred_points_seen": int(vis.seen.sum()),
        "pred_instances": len(pred.instances),
    }
    row["pred"] = str(pred.path)
    row["gt"] = str(gt.path)
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return SceneEvaluation(gt.name, row, labels.confusion, labels.instance_stats,
                           labels.panoptic_stats, labels.gt_labels, labels.gt_instances,
                           dict(pred.instances))


@dataclass
class LabelEvaluation:
    """The label part of a scene's evaluation.

    Attributes:
        metrics: miou, ap, ap50, ap25, pq, sq, rq (+ things / stuff) and the per-class
            tables, as in a result row.
        confusion, instance_stats, panoptic_stats: for pooling over scenes.
        gt_labels, gt_instances: (V,) the prediction on every ground-truth vertex.
        scored: (V,) bool, the ground-truth vertices the protocol scores.
    """

    metrics: dict
    confusion: np.ndarray
    instance_stats: InstanceSceneStats
    panoptic_stats: PanopticStats
    gt_labels: np.ndarray
    gt_instances: np.ndarray
    scored: np.ndarray


def evaluate_labels(pred: Prediction, gt: GroundTruth, config: EvalConfig | None = None
                    ) -> LabelEvaluation:
    """Semantic, instance and panoptic metrics on the ground-truth vertices the protocol
    scores (step 3 of the module docstring), without the geometry."""
    config = config or EvalConfig()
    labels_on_gt, inst_on_gt = transfer_to_gt(pred, gt)
    if config.protocol == "seen":
        seen = gt.vertex_seen
    else:
        seen = np.ones(gt.mesh.num_vertices, dtype=bool)
    gl = gt.mesh.labels.astype(np.int64)[seen]
    gi = gt.mesh.instances.astype(np.int64)[seen]
    confusion = confusion_matrix(gl, labels_on_gt[seen])
    inst_stats = instance_scene_stats(gl, gi, inst_on_gt[seen], pred.instances,
                                      config.min_region_vertices)
    pq_stats = panoptic_scene_stats(gl, gi, labels_on_gt[seen], inst_on_gt[seen],
                                    {i: c for i, (c, _) in pred.instances.items()})
    metrics = _label_metrics([confusion], [inst_stats], [pq_stats])
    return LabelEvaluation(metrics, confusion, inst_stats, pq_stats, labels_on_gt,
                           inst_on_gt, seen)


def _label_metrics(confusions: Sequence[np.ndarray], inst: Sequence[InstanceSceneStats],
                   pq: Sequence[PanopticStats]) -> dict:
    sem = semantic_metrics(np.sum(confusions, axis=0))
    ins = instance_metrics(inst)
    pan = panoptic_metrics(pq)
    out = {"miou": sem.miou * 100, "ap": ins.ap, "ap50": ins.ap50, "ap25": ins.ap25}
    for key in ("pq", "sq", "rq", "pq_things", "sq_things", "rq_things", "pq_stuff",
                "sq_stuff", "rq_stuff"):
        out[key] = getattr(pan, key)
    out["iou_per_class"] = sem.per_class()
    out["ap_per_class"] = ins.per_class
    out["pq_per_class"] = pan.per_class
    return out


def summarize(evaluations: Sequence[SceneEvaluation]) -> dict:
    """The result over several scenes: geometry and depth metrics averaged over scenes,
    label metrics pooled (module docstring). One scene: its own metrics."""
    if not evaluations:
        raise ValueError("no scene to summarize")
    protocols = sorted({e.row.get("protocol", "benchmark") for e in evaluations})
    if len(protocols) > 1:
        raise ValueError(f"scenes scored under different protocols: {protocols}")
    out: dict = {"scene": "mean" if len(evaluations) > 1 else evaluations[0].name,
                 "num_scenes": len(evaluations), "protocol": protocols[0]}
    for key in GEOMETRY_KEYS:
        out[key] = float(np.mean([e.row[key] for e in evaluations]))
    out.update(_label_metrics([e.confusion for e in evaluations],
                              [e.instance_stats for e in evaluations],
                              [e.panoptic_stats for e in evaluations]))
    return out


def evaluate_scene(pred_dir: str | Path, gt_dir: str | Path,
                   config: EvalConfig | None = None) -> dict:
    """All metrics of one prediction folder against one ground-truth scene (a row)."""
    config = config or EvalConfig()
    pred = load_prediction(pred_dir)
    gt = load_ground_truth(gt_dir, config)
    return evaluate_prediction(pred, gt, config).row


def evaluate_many(pairs: Iterable[tuple[str | Path, str | Path]],
                  config: EvalConfig | None = None,
                  progress: Callable[[str], None] | None = None,
                  ) -> tuple[list[SceneEvaluation], dict]:
    """Evaluate (prediction folder, scene folder) pairs.

    Every prediction is read and every scene's annotation files are found before any
    scene is evaluated, so bad input fails fast.

    Returns:
        The per-scene evaluations (`.row` each) and the summary (`summarize`).
    """
    config = config or EvalConfig()
    pairs = [(Path(p), Path(g)) for p, g in pairs]
    if not pairs:
        raise EvalInputError("no prediction / scene pairs to evaluate")
    for p, g in pairs:
        load_prediction(p)
        find_gt_files(g)
    evaluations = []
    for n, (p, g) in enumerate(pairs):
        pred = load_prediction(p)
        gt = load_ground_truth(g, config)
        ev = evaluate_prediction(pred, gt, config)
        evaluations.append(ev)
        if progress is not None:
            progress(f"[{n + 1}/{len(pairs)}] {ev.name}: {ev.row['counts']['frames']} "
                     f"frames, {ev.row['seconds']:.1f} s")
    return evaluations, summarize(evaluations)


def pair_folders(preds: Sequence[str | Path], gts: Sequence[str | Path]
                 ) -> list[tuple[Path, Path]]:
    """The (prediction, scene) pairs of the command line.

    - N predictions and N scenes: paired in order.
    - One prediction folder and one folder that is not itself a scene (it holds no
      `*_vh_clean_2.labels.ply`): each subfolder of the prediction folder named like a
      scene folder of the ground-truth folder is paired with it; prediction subfolders
      without a matching scene are skipped unless they hold a mesh.ply (then an error).

    Raises:
        EvalInputError: different counts, a missing folder, or no pair at all.
    """
    preds = [Path(p) for p in preds]
    gts = [Path(g) for g in gts]
    if len(preds) != len(gts):
        raise EvalInputError(f"--pred lists {len(preds)} folders but --gt {len(gts)}")
    for path in (*preds, *gts):
        if not path.is_dir():
            raise EvalInputError(f"{path}: folder does not exist")
    if len(preds) == 1 and not _is_scene(gts[0]) and not (preds[0] / "mesh.ply").exists():
        pred_root, gt_root = preds[0], gts[0]
        pairs = []
        for sub in sorted(p for p in pred_root.iterdir() if p.is_dir()):
            scene = gt_root / sub.name
            if scene.is_dir():
                pairs.append((sub, scene))
            elif (sub / "mesh.ply").exists():
                raise EvalInputError(f"{scene}: no ground-truth scene for prediction {sub}")
        if not pairs:
            raise EvalInputError(f"{pred_root}: no subfolder named like a scene of "
                                 f"{gt_root}")
        return pairs
    return list(zip(preds, gts))


def _is_scene(path: Path) -> bool:
    return any(path.glob("*_vh_clean_2.labels.ply"))


# --------------------------------------------------------------------------- output


def metrics_document(evaluations: Sequence[SceneEvaluation], summary: dict,
                     config: EvalConfig) -> dict:
    """What metrics.json holds: the summary's keys at the top level (`protocol` among
    them, with `protocol_description`), `scenes` (one row per scene), `config` and
    `version`; NaN / inf written as null."""
    doc = {"version": METRICS_VERSION, **summary,
           "protocol_description": PROTOCOLS[config.protocol],
           "scenes": [e.row for e in evaluations], "config": asdict(config)}
    return _jsonable(doc)


def write_metrics(path: str | Path, evaluations: Sequence[SceneEvaluation], summary: dict,
                  config: EvalConfig) -> Path:
    """Write `metrics_document` to `path` (atomically; its folder must exist)."""

    path = Path(path)
    text = json.dumps(metrics_document(evaluations, summary, config), indent=1,
                      allow_nan=False)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp",
                               dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _jsonable(value: object) -> object:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, Path):
        return str(value)
    return value
