"""Fusion: panoptic fragments into the global scene, with an incremental mesh.

    FusionStage(scene_config, recorder=None)     PanopticMsg -> SceneUpdateMsg

Each fragment is fused into the scene the stage holds (`eprecon.fusion.fuse`: sparse
TSDF with class and instance per voxel, instances merged on voxel IoU > 0.05) and
published (`eprecon.fusion.online.publish`: classes voted, refined where the camera has
left, the floor rule, islands and instances from components, with ids that persist from
fragment to fragment); then only the mesh blocks whose voxels or published labels
changed are re-extracted (`update_mesh` on a `MeshCache`), and the scene mesh
(coloured by class) and the instance boxes (labelled with their ids, coloured by class)
go to the recorder. The scene published after the last fragment is the result: at end of
stream `finish()` only extracts its mesh in one marching-cubes run over the whole scene
(`extract_scene_mesh`, as `eprecon.inference.reconstruct_sequence` does) and logs it;
`result()` is what the run writes. After a Ctrl-C drain `finish()` runs too, so the
result is the scene so far.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from eprecon.fusion.mesh import (
    MeshCache,
    empty_mesh_cache,
    extract_scene_mesh,
    scene_mesh,
    update_mesh,
)
from eprecon.fusion.online import PublishedScene, empty_published, publish, relabelled_keys
from eprecon.fusion.scene import (
    SceneConfig,
    SceneDelta,
    SceneState,
    block_of_keys,
    empty_scene,
    fuse,
)
from eprecon.geometry.mesh import Mesh
from eprecon.inference import instance_list
from eprecon.model.refiner import SceneRefiner
from pipeline.graph import Stage
from pipeline.messages import PanopticMsg, SceneUpdateMsg
from pipeline.record.tee import Recorder

__all__ = ["FusionStage", "InstanceBoxes", "ScenePayload", "SceneResult", "instance_boxes"]


@dataclass(frozen=True, eq=False)
class InstanceBoxes:
    """Axis-aligned boxes of the scene's instances, world metres.

    Attributes:
        ids: (I,) int64 instance ids; labels: (I,) int64 NYU40 classes.
        centers_m, half_sizes_m: (I, 3) float64.
    """

    ids: np.ndarray
    labels: np.ndarray
    centers_m: np.ndarray
    half_sizes_m: np.ndarray


def instance_boxes(scene: SceneState) -> InstanceBoxes:
    """The box around each instance's voxels (voxel extents, not centres)."""
    inst = scene.instance
    things = inst > 0
    if not bool(things.any()):
        z = np.zeros(0, np.int64)
        return InstanceBoxes(z, z, np.zeros((0, 3)), np.zeros((0, 3)))
    coords = scene.coords()[things]
    ids, rows = torch.unique(inst[things], return_inverse=True)
    lo = torch.full((len(ids), 3), torch.iinfo(torch.int64).max, dtype=torch.int64)
    hi = torch.full((len(ids), 3), torch.iinfo(torch.int64).min, dtype=torch.int64)
    index = rows[:, None].expand(-1, 3)
    lo = lo.scatter_reduce(0, index, coords, reduce="amin")
    hi = hi.scatter_reduce(0, index, coords, reduce="amax")
    size = scene.config.voxel_size_m
    lo_m = lo.double() * size
    hi_m = (hi + 1).double() * size
    table = scene.instances
    table_rows = table.rows(ids)
    labels = torch.where(table_rows >= 0, table.labels[table_rows.clamp(min=0)],
                         torch.zeros_like(ids))
    return InstanceBoxes(ids.numpy(), labels.numpy(), ((lo_m + hi_m) / 2).numpy(),
                         ((hi_m - lo_m) / 2).numpy())


@dataclass(frozen=True, eq=False)
class ScenePayload:
    """What fusing one fragment did (the payload of `SceneUpdateMsg`).

    Attributes:
        scene: the fused scene after the fragment (immutable).
        delta: what changed (voxel keys, dirty mesh blocks, instance merges).
        mesh_faces: faces of the incremental scene mesh after the fragment.
        published: the scene as published after it (classes and instances a user sees).
    """

    scene: SceneState
    delta: SceneDelta
    mesh_faces: int
    published: PublishedScene

    def tensors(self) -> dict[str, np.ndarray]:
        """delta/{changed_keys, removed_keys, dirty_blocks, removed_instances} int64,
        merges/{local_ids, global_ids, merged, iou}, instances/{ids, labels, scores,
        voxels} (the table after the fragment), scene_voxels and mesh_faces (1,) int64,
        published/{ids, labels, voxels, first_fragment} (the published instances) and
        id_changes/{merged_from, merged_into, split_from, split_into, new_ids}."""
        d, t = self.delta, self.scene.instances
        out = {f"delta/{n}": getattr(d, n).numpy() for n in
               ("changed_keys", "removed_keys", "dirty_blocks", "removed_instances")}
        for n in ("local_ids", "global_ids", "merged", "iou"):
            out[f"merges/{n}"] = getattr(d.merges, n).numpy()
        for n in ("ids", "labels", "scores", "voxels"):
            out[f"instances/{n}"] = getattr(t, n).numpy()
        pt = self.published.scene.instances
        for n in ("ids", "labels", "voxels", "first_fragment"):
            out[f"published/{n}"] = getattr(pt, n).numpy()
        ch = self.published.changes
        for n in ("merged_from", "merged_into", "split_from", "split_into", "new_ids"):
            out[f"id_changes/{n}"] = getattr(ch, n).numpy()
        out["scene_voxels"] = np.array([self.scene.num_voxels], dtype=np.int64)
        out["mesh_faces"] = np.array([self.mesh_faces], dtype=np.int64)
        return out


@dataclass(frozen=True, eq=False)
class SceneResult:
    """The scene at the end of a run.

    Attributes:
        scene: the fused scene.
        mesh: its mesh (world metres, per-vertex NYU40 `labels` and `instances`).
        instances: {instance id: (NYU40 class, score)} of the ids the scene still holds.
        fragments: fragments fused.
    """

    scene: SceneState
    mesh: Mesh
    instances: dict[int, tuple[int, float]]
    fragments: int


class FusionStage(Stage):
    """PanopticMsg -> SceneUpdateMsg (see the module docstring).

    Args:
        config: the scene's settings (its voxel size must be the model's fine voxel).
        recorder: gets the scene mesh and instance boxes after every fragment, and the
            final mesh at end of stream.
        log_mesh_every: log the incremental mesh every n-th fragment (the final mesh is
            always logged); meshing itself is incremental either way.
        refiner: the model's scene refiner (`EPRecon.refiner`), run after every fragment
            on the voxels whose context it changed (`publish`), or None.

    Public state: `scene` (the fused `SceneState` so far), `published` (the
    `PublishedScene` after the last fragment), `mesh_cache` (of the published scene),
    `fragments`.
    """

    name = "fusion"

    def __init__(self, config: SceneConfig | None = None, *, recorder: Recorder | None = None,
                 log_mesh_every: int = 1, refiner: SceneRefiner | None = None) -> None:
        if int(log_mesh_every) < 1:
            raise ValueError(f"log_mesh_every must be >= 1, got {log_mesh_every}")
        self.config = config or SceneConfig()
        self.recorder = recorder
        self.log_mesh_every = int(log_mesh_every)
        self.refiner = refiner
        self.scene: SceneState = empty_scene(self.config)
        self.published: PublishedScene = empty_published(self.config)
        self.mesh_cache: MeshCache = empty_mesh_cache(self.config)
        self.fragments = 0
        self._final: SceneResult | None = None
        self._last: tuple[int, int, float] = (0, 0, 0.0)  # fragment, frame, timestamp_s

    def process(self, msg: PanopticMsg) -> list[SceneUpdateMsg]:
        if not isinstance(msg, PanopticMsg):
            raise TypeError(f"the fusion stage takes PanopticMsg, got {type(msg).__name__}")
        self.scene, delta = fuse(self.scene, msg.payload.result())
        prev = self.published
        self.published = publish(prev, self.scene, msg.fragment, self.refiner)
        relabelled = block_of_keys(relabelled_keys(prev.scene, self.published.scene),
                                   self.config.block_voxels)
        dirty = torch.unique(torch.cat([delta.dirty_blocks, relabelled]), dim=0)
        self.mesh_cache = update_mesh(self.mesh_cache, self.published.scene, dirty)
        self.fragments += 1
        self._final = None
        frame = int(msg.window.frames[-1].index) if msg.window is not None else msg.fragment
        self._last = (msg.fragment, frame, msg.timestamp_s)
        if self.recorder is not None and self.recorder.enabled:
            ch = self.published.changes
            self.recorder.log_id_changes(
                msg.fragment, list(zip(ch.merged_from.tolist(), ch.merged_into.tolist())),
                list(zip(ch.split_from.tolist(), ch.split_into.tolist())), frame=frame)
            if self.fragments % self.log_mesh_every == 0:
                self._log(scene_mesh(self.mesh_cache))
        return [SceneUpdateMsg(msg.fragment, msg.timestamp_s,
                               ScenePayload(self.scene, delta, self.mesh_cache.num_faces,
                                            self.published),
                               msg.window)]

    def _log(self, mesh: Mesh, scene: SceneState | None = None) -> None:
        assert self.recorder is not None
        fragment, frame, ts = self._last
        self.recorder.log_mesh(mesh, fragment, frame=frame, timestamp_s=ts)
        boxes = instance_boxes(self.published.scene if scene is None else scene)
        self.recorder.log_boxes(fragment, boxes.centers_m, boxes.half_sizes_m, boxes.labels,
                                boxes.ids, frame=frame, timestamp_s=ts)

    def finish(self) -> list[SceneUpdateMsg]:
        result = self.result()
        if self.recorder is not None and self.recorder.enabled and self.fragments:
            self._log(result.mesh, result.scene)
            self.recorder.flush()
        return []

    def result(self) -> SceneResult:
        """The scene so far: the last published scene (classes voted and refined, floor
        fixed, instances regrouped with the ids the walk gave them), its mesh (one
        marching-cubes run over the whole scene, cached until the next fragment) and
        instance list."""
        if self._final is None:
            scene = self.published.scene
            self._final = SceneResult(scene, extract_scene_mesh(scene), instance_list(scene),
                                      self.fragments)
        return self._final
