"""Training of the scene refiner (`eprecon.model.refiner`): `eprecon train --stage refiner`.

The refiner learns to predict a fused scene's voxel classes from their context, so it
learns from the scenes the rest of the network reconstructs: each training (and
validation) scene is first reconstructed with the `init` network, monocular, as
`eprecon run` would (plane-sweep depth, no end-of-sequence passes), and its voxels get
the class of the nearest ground-truth mesh vertex within `label_radius_m` (farther
voxels are ignored). Those scenes are cached in `out_dir/scenes/` (coordinates, TSDF,
classes, targets; ~2 MB a room), so that a resumed run, or one with other refiner sizes,
does not reconstruct again. Then the MLP trains on random batches of voxels drawn from
every training scene (at most `max_voxels_per_scene` each, so that large rooms do not
dominate), with class-balanced cross-entropy. Only `model.refiner` trains; every other
weight of `init` is written back unchanged.

    result = train_refiner(RefinerTrainConfig(data_dir="data/train", out_dir="runs/refiner",
                                              init="weights/eprecon_cpu.safetensors"))

A network reconstructs its training rooms better than rooms it never saw: on its own 93
training rooms the shipped cue network's classes reach a voxel mIoU of ~56 (2026-12-18),
on validation rooms ~20, so a refiner trained on those scenes learns to trust classes
that at test time are wrong. `scene_networks` names other networks for some training
scenes (by folder-name prefix), e.g. an earlier cue network that never saw those rooms,
so that the refiner also learns from classes that err as they will on new rooms (a data
folder may link one room in twice, under two names, for both).

With `distill` the refiner learns another refiner instead of the ground truth: `init`'s
(the teacher, e.g. the shipped five-member ensemble), its class distribution on every voxel
of the scenes, so that a single small MLP gives the ensemble's classes at a fraction of its
cost; validation then also reports the teacher's mIoU and how often the two agree.

Validation reports the voxel mIoU and accuracy of the refined classes on the validation
scenes' labelled voxels, beside those of the classes the scene had before (`miou_before`),
in `val.csv`; `train.csv` logs the loss; best.safetensors keeps the weights of the best
refined mIoU. The shared training loop (`eprecon.train.trainer`) runs the stage and
resumes it from `out_dir/last.safetensors`. Needs scenes with +z up (the features include
heights above the floor); others are skipped with a warning.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from scipy.spatial import cKDTree
from torch import Tensor, nn

from eprecon.data.frames import DataError
from eprecon.data.labels import NUM_CLASSES
from eprecon.data.readers import open_sequence
from eprecon.eval.evaluate import find_gt_files, read_gt_mesh
from eprecon.fusion.regroup import floor_height
from eprecon.fusion.scene import SceneConfig
from eprecon.inference import InferenceConfig, load_model, reconstruct_sequence, views_of_reader
from eprecon.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_weights,
    read_checkpoint,
)
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.refiner import (
    RefinerConfig,
    SceneRefiner,
    class_index,
    join_refiners,
    refiner_features,
)
from eprecon.train.dataset import read_splits
from eprecon.train.part import PartStage
from eprecon.train.trainer import (
    RunSettings,
    StageContext,
    TrainResult,
    run_training,
    single_process_settings,
)

log = logging.getLogger(__name__)

SCENES = "scenes"


@dataclass(frozen=True)
class RefinerTrainConfig:
    """One run of the refiner's stage.

    Attributes:
        data_dir: dataset folder (ScanNet-layout scenes with ground-truth meshes and a
            `splits.json`).
        out_dir: checkpoints, logs and the scene cache (a run there is resumed).
        init: the whole network whose scenes the refiner learns from (required); its
            other weights are kept as they are.
        scene_networks: (prefix, checkpoint) pairs: a training scene whose folder name
            starts with a prefix is reconstructed by that network instead of `init` (the
            first matching pair wins); validation scenes always by `init`.
        refiner: the refiner's sizes, a single one (members 1); None: init's own if it
            has one, a member's of an ensemble, else the default (`resolved`: the one
            trained). Ignored when resuming (the run's own checkpoint wins).
        fresh_refiner: start the refiner from its initial values even when `init` has a
            trained one (always so when it has none). The features are normalised anew
            on the training scenes, which suits an init's refiner only when it learnt
            from the same network's scenes; a network with a new cue network wants a
            refiner of its own. An init whose refiner is an ensemble needs it (an
            ensemble does not train on).
        join_init_refiner: the final checkpoint's refiner is an ensemble of `init`'s
            refiner (each member of an ensemble) and the one trained here
            (`eprecon.model.refiner.join_refiners`); needs `fresh_refiner` and an init
            with a refiner. `last.safetensors` and `best.safetensors` keep the trained
            one alone.
        distill: the refiner learns `init`'s refiner (the teacher, an ensemble as the
            shipped one) rather than the ground truth: its class distribution
            (KL divergence to the softmax of the teacher's output) on every voxel of the
            scenes, labelled or not. Why: a refiner with the ensemble's answers at a
            fraction of its cost can run after every fragment. Implies a fresh refiner;
            not with `join_init_refiner`.
        refiner_hidden: the hidden width of the refiner trained (None: as `refiner`, or
            init's); its other sizes stay init's, whose features it reads.
        max_steps: the run's length in optimizer steps.
        batch_size: voxels per optimizer step.
        lr: peak learning rate (AdamW).
        warmup_steps: optimizer steps of linear warm-up from 0; then cosine decay.
        min_lr_ratio: the last step's learning rate, as a fraction of `lr`.
        weight_decay: AdamW's decoupled decay, on weights of 2 or more dimensions only.
        grad_clip: global gradient-norm clip (<= 0: none).
        class_balance: class weights (frequency ** -class_balance), normalised; 0: none.
        max_voxels_per_scene: labelled voxels drawn from each training scene.
        label_radius_m: a voxel's target is the nearest ground-truth vertex's class when
            it lies within this distance, else it is ignored.
        max_frames: use at most this many frames of each scene (None: all); for tests.
        val_every: optimizer steps between validations (0: after the last step only).
        log_every: optimizer steps a train.csv row sums up.
        checkpoint_every: optimizer steps between periodic checkpoints.
        time_budget_s: stop cleanly, with a checkpoint, before this many seconds.
        threads: torch threads; None: leave torch's setting (`resolved`: torch's count).
        seed: a fresh refiner's initial values, voxel draws and batches.
    """

    data_dir: str
    out_dir: str
    init: str
    scene_networks: tuple[tuple[str, str], ...] = ()
    refiner: RefinerConfig | None = None
    fresh_refiner: bool = False
    join_init_refiner: bool = False
    distill: bool = False
    refiner_hidden: int | None = None
    max_steps: int = 3000
    batch_size: int = 1024
    lr: float = 2e-3
    warmup_steps: int = 100
    min_lr_ratio: float = 0.01
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    class_balance: float = 0.5
    max_voxels_per_scene: int = 40000
    label_radius_m: float = 0.1
    max_frames: int | None = None
    val_every: int = 500
    log_every: int = 50
    checkpoint_every: int = 500
    time_budget_s: float | None = None
    threads: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("max_steps", "batch_size", "log_every", "checkpoint_every",
                     "max_voxels_per_scene"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.val_every < 0 or self.warmup_steps < 0:
            raise ValueError("val_every and warmup_steps must be >= 0")
        if not self.lr > 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"lr must be > 0 and min_lr_ratio in [0, 1], got {self.lr}, "
                             f"{self.min_lr_ratio}")
        pairs = tuple((str(p), str(c)) for p, c in self.scene_networks)
        if any(not p for p, _ in pairs):
            raise ValueError("scene_networks prefixes must not be empty")
        object.__setattr__(self, "scene_networks", pairs)
        if not isinstance(self.fresh_refiner, bool):
            raise ValueError(f"fresh_refiner must be a bool, got {self.fresh_refiner!r}")
        if self.refiner is not None and self.refiner.members != 1:
            raise ValueError(f"the refiner stage trains a single refiner (members 1), got "
                             f"members {self.refiner.members}; join_refiners joins trained "
                             "ones")
        if self.join_init_refiner and not self.fresh_refiner:
            raise ValueError("join_init_refiner needs fresh_refiner (a refiner of its own "
                             "to join to init's)")
        if not isinstance(self.distill, bool):
            raise ValueError(f"distill must be a bool, got {self.distill!r}")
        if self.distill and self.join_init_refiner:
            raise ValueError("distill trains a refiner to replace init's, not to join it "
                             "(join_init_refiner)")
        if self.refiner_hidden is not None and (isinstance(self.refiner_hidden, bool) or
                                                not isinstance(self.refiner_hidden, int) or
                                                self.refiner_hidden < 1):
            raise ValueError(f"refiner_hidden must be a positive integer or None, got "
                             f"{self.refiner_hidden!r}")
        if self.class_balance < 0 or not self.label_radius_m > 0:
            raise ValueError("class_balance must be >= 0 and label_radius_m > 0")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1 or None, got {self.max_frames}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"time_budget_s must be positive, got {self.time_budget_s}")

    def resolved(self, start: ModelConfig, resumed: bool) -> RefinerTrainConfig:
        """This config with every None that depends on something else spelled out:
        `refiner` the refiner trained (resuming: `start`'s, the run's own; else as
        `refiner` says, from `start`, init's stored config), `threads` torch's count
        now. A resolved config resolves to itself (for the same arguments).

        Args:
            start: the network the run starts from: the checkpoint resumed, else init's
                stored config.
            resumed: `start` is the run's own checkpoint.
        """
        if resumed:
            refiner = start.refiner
            if refiner is None:
                raise ValueError("a resumed refiner run's checkpoint holds no refiner")
        else:
            own = dataclasses.replace(start.refiner, members=1) if start.refiner else None
            refiner = self.refiner or own or RefinerConfig()
            if self.refiner_hidden is not None:
                refiner = dataclasses.replace(refiner, hidden=self.refiner_hidden)
        threads = self.threads if self.threads is not None else torch.get_num_threads()
        return dataclasses.replace(self, refiner=refiner, threads=threads)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=str))

    def run_settings(self) -> RunSettings:
        """The trainer's settings of this run (warm-up and cosine decay; one process)."""
        return single_process_settings(self, "refiner")


@dataclass(frozen=True)
class CachedScene:
    """A reconstructed scene's voxels as the refiner sees them.

    Attributes:
        coords: (V, 3) int64 global voxel indices. tsdf: (V,) float32.
        semantic: (V,) int64 NYU40 ids the fragments gave. target: (V,) int64 training
            ids 0..19 of the nearest ground-truth vertex, -1 = ignored.
        voxel_size_m: their size, metres; floor_z: the floor's z voxel index or -1.
    """

    coords: Tensor
    tsdf: Tensor
    semantic: Tensor
    target: Tensor
    voxel_size_m: float
    floor_z: int

    def features(self, config: RefinerConfig) -> Tensor:
        return refiner_features(self.coords, self.tsdf, self.semantic, self.voxel_size_m,
                                None if self.floor_z < 0 else self.floor_z, config)


def voxel_targets(coords: Tensor, voxel_size_m: float, vertices: np.ndarray,
                  labels: np.ndarray, radius_m: float) -> Tensor:
    """Training ids (0..19) of the nearest ground-truth vertex of each voxel centre.

    Args:
        coords: (V, 3) int64 voxel indices. vertices: (M, 3) float metres, M >= 1.
        labels: (M,) NYU40 ids of the vertices. radius_m: farther voxels get -1.
    Returns:
        (V,) int64; -1 where the nearest vertex is farther than `radius_m` or its class
        is not one of the 20.
    """
    if coords.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64)
    centres = (coords.double().numpy() + 0.5) * voxel_size_m
    dist, j = cKDTree(np.asarray(vertices, dtype=np.float64)).query(centres, workers=-1)
    cls = class_index(torch.from_numpy(np.asarray(labels)[j].astype(np.int64))) - 1
    return torch.where(torch.from_numpy(dist <= radius_m), cls, torch.full_like(cls, -1))


def _reconstruct(net: EPRecon, scene_dir: Path, radius_m: float, max_frames: int | None
                 ) -> CachedScene | None:
    reader = open_sequence(scene_dir, load_depth=False, load_labels=False)
    if reader.up_axis != "+z":
        log.warning("%s: up axis unknown; skipped (the refiner needs +z up)", scene_dir)
        return None
    mesh = read_gt_mesh(find_gt_files(scene_dir))
    # The classes the refiner sees at inference: the votes alone (the floor rule and the
    # islands run after it there).
    scene_cfg = SceneConfig(voxel_size_m=net.config.voxel_size_m, regroup_min_voxels=0,
                            floor_band_voxels=0, island_max_voxels=0, refine_classes=False)
    out = reconstruct_sequence(net, views_of_reader(reader, max_frames),
                               InferenceConfig(fbv_z_min_m=-0.2, scene=scene_cfg))
    st = out.scene
    coords = st.coords()
    fz = floor_height(st)
    target = voxel_targets(coords, st.config.voxel_size_m, mesh.vertices, mesh.labels,
                           radius_m)
    return CachedScene(coords, st.tsdf.float(), st.semantic.long(), target,
                       st.config.voxel_size_m, -1 if fz is None else fz)


def cached_scene(net: EPRecon, scene_dir: Path, cache_dir: Path, radius_m: float,
                 max_frames: int | None = None) -> CachedScene | None:
    """The scene from `cache_dir` when there, else reconstructed and written there
    (atomically). None for a scene that cannot be used (up axis unknown). The cache is
    keyed by the scene's name only: a run folder belongs to one init network."""
    path = cache_dir / f"{scene_dir.name}.safetensors"
    if path.is_file():
        t = load_file(str(path))
        return CachedScene(t["coords"].long(), t["tsdf"].float(), t["semantic"].long(),
                           t["target"].long(), float(t["voxel_size_m"]), int(t["floor_z"]))
    scene = _reconstruct(net, scene_dir, radius_m, max_frames)
    cache_dir.mkdir(parents=True, exist_ok=True)
    if scene is None:
        return None
    tmp = path.with_suffix(".tmp")
    save_file({"coords": scene.coords.to(torch.int32).contiguous(),
               "tsdf": scene.tsdf.to(torch.float16).contiguous(),
               "semantic": scene.semantic.to(torch.int16).contiguous(),
               "target": scene.target.to(torch.int8).contiguous(),
               "voxel_size_m": torch.tensor(scene.voxel_size_m, dtype=torch.float64),
               "floor_z": torch.tensor(scene.floor_z, dtype=torch.int64)}, str(tmp))
    tmp.replace(path)
    return scene


def voxel_miou(pred: Tensor, target: Tensor, num_classes: int = NUM_CLASSES) -> float:
    """Mean IoU (percent) over the classes present in `target` (training ids; -1 ignored)
    of (N,) predictions."""
    keep = target >= 0
    pred, target = pred[keep], target[keep]
    ious = []
    for c in range(num_classes):
        t = target == c
        if t.any():
            p = pred == c
            ious.append(float((p & t).sum()) / float((p | t).sum()))
    return 100.0 * float(np.mean(ious)) if ious else 0.0


class RefinerStage(PartStage):
    """Stage refiner: random batches of labelled voxels of the reconstructed training
    scenes, the scene refiner alone trained."""

    title = "EPRecon scene refiner"
    val_curves = (("miou", "val voxel mIoU / 100", 0.01),
                  ("miou_before", "val before / 100", 0.01))

    def __init__(self, cfg: RefinerTrainConfig, ctx: StageContext) -> None:
        self.cfg, self.say = cfg, ctx.say
        say = ctx.say
        data_dir, out = Path(cfg.data_dir), Path(cfg.out_dir)
        splits = read_splits(data_dir / "splits.json")
        train_names, val_names = splits["train"], splits["val"]
        for _, path in cfg.scene_networks:
            read_checkpoint(path)  # a bad file fails now, not after hours of reconstruction
        ckpt = ctx.resume
        resume = ckpt is not None
        mcfg = ckpt.config if ckpt is not None else read_checkpoint(cfg.init).config
        fresh = not resume and (cfg.fresh_refiner or cfg.distill or mcfg.refiner is None)
        self.init_refiner = None
        if cfg.join_init_refiner or cfg.distill:
            init_net, _, _ = load_checkpoint(cfg.init)
            if init_net.refiner is None:
                raise CheckpointError(cfg.init, "has no scene refiner to "
                                      + ("learn from (distill)" if cfg.distill
                                         else "join (join_init_refiner)"))
            self.init_refiner = init_net.refiner.eval()
        ensemble_init = not resume and mcfg.refiner is not None and mcfg.refiner.members != 1
        if ensemble_init and not fresh:
            raise CheckpointError(cfg.init, "its refiner is an ensemble "
                                            f"({mcfg.refiner.members} members), which does "
                                            "not train on: train a fresh refiner from it "
                                            "(fresh_refiner), or start from a network with "
                                            "a single refiner")
        # An ensemble init's weights load into its own shapes; its refiner is replaced
        # below.
        load_cfg = mcfg if ensemble_init else None
        if ckpt is not None and mcfg.refiner is None:
            raise CheckpointError(ckpt.path, "holds a model without a scene refiner")
        self.cfg = cfg = cfg.resolved(mcfg, resume)
        assert cfg.refiner is not None
        mcfg = dataclasses.replace(mcfg, refiner=cfg.refiner)
        rcfg = cfg.refiner
        self.model_config = mcfg
        torch.manual_seed(cfg.seed)
        model = EPRecon(load_cfg or mcfg)
        load_weights(model, ckpt.path if ckpt is not None else cfg.init,
                     allow_missing=not resume)
        if fresh:
            # The same initial values whether init had a refiner or not.
            torch.manual_seed(cfg.seed)
            model.refiner = SceneRefiner(rcfg)
            model.config = mcfg
        model.eval()
        model.requires_grad_(False)
        assert model.refiner is not None
        self.model, self.refiner = model, model.refiner

        # Scenes: reconstructed by the network as it is (the refiner plays no part there).
        cache = out / SCENES
        t0 = time.perf_counter()
        others: dict[str, EPRecon] = {}

        def network_of(name: str, training: bool) -> EPRecon:
            for prefix, path in cfg.scene_networks if training else ():
                if name.startswith(prefix):
                    if path not in others:
                        others[path] = load_model(path)
                    return others[path]
            return model

        def scenes(names: list[str], training: bool) -> list[tuple[str, CachedScene]]:
            got = []
            for i, name in enumerate(names):
                t = time.perf_counter()
                with torch.no_grad():
                    sc = cached_scene(network_of(name, training), data_dir / name, cache,
                                      cfg.label_radius_m, cfg.max_frames)
                if sc is not None:
                    got.append((name, sc))
                    say(f"scene {i + 1}/{len(names)} {name}: {sc.coords.shape[0]} voxels, "
                        f"{int((sc.target >= 0).sum())} labelled "
                        f"({time.perf_counter() - t:.1f} s)")
            return got

        train_scenes = scenes(train_names, True)
        val_scenes = scenes(val_names, False)
        others.clear()
        if not train_scenes:
            raise DataError(data_dir, "no usable training scene for the refiner (+z up and "
                                      "a ground-truth mesh needed)")
        self.gen = torch.Generator().manual_seed(cfg.seed)
        xs, ys = [], []
        for _, sc in train_scenes:
            f = sc.features(rcfg)
            keep = torch.nonzero(sc.target >= 0 if not cfg.distill else
                                 torch.ones_like(sc.target, dtype=torch.bool)).squeeze(1)
            if keep.numel() > cfg.max_voxels_per_scene:
                keep = keep[torch.randperm(keep.numel(),
                                           generator=self.gen)[:cfg.max_voxels_per_scene]]
            xs.append(f[keep])
            ys.append(sc.target[keep])
        self.x_train, self.y_train = torch.cat(xs), torch.cat(ys)
        # Distilling: the teacher's class distribution on every training voxel, once.
        self.p_train = self._teacher_probs(self.x_train) if cfg.distill else None
        self.val_sets = []
        for _, sc in val_scenes:
            keep = sc.target >= 0
            self.val_sets.append((sc.features(rcfg)[keep], sc.target[keep],
                                  class_index(sc.semantic[keep]) - 1))
        say(f"{len(self.y_train)} training voxels of {len(train_scenes)} scenes, "
            f"{sum(len(v[1]) for v in self.val_sets)} validation voxels of "
            f"{len(self.val_sets)} ({time.perf_counter() - t0:.0f} s)")
        if len(self.y_train) == 0 or not bool((self.y_train >= 0).any()):
            raise DataError(data_dir, "no training voxel lies near the ground-truth mesh")
        freq = torch.bincount(self.y_train[self.y_train >= 0],
                              minlength=rcfg.num_classes).double() + 1.0
        prior = freq / freq.sum()
        weight = prior ** -cfg.class_balance
        self.weight = (weight / (weight * prior).sum()).float()
        self.refiner.requires_grad_(True)
        if ckpt is None:
            self.refiner.set_normalisation(self.x_train)

    @torch.no_grad()
    def _teacher_probs(self, features: Tensor, batch: int = 65536) -> Tensor:
        assert self.init_refiner is not None
        return torch.cat([self.init_refiner(features[i:i + batch]).softmax(1)
                          for i in range(0, len(features), batch)])

    @property
    def trained(self) -> torch.nn.Module:
        return self.refiner

    def restore(self, meta: dict[str, Any], tensors: dict[str, Tensor]) -> None:
        super().restore(meta, tensors)
        if "dropout_rng" in tensors:
            # Checkpoints that keep torch's generator (which dropout draws from) as a
            # tensor rather than in their metadata.
            torch.set_rng_state(tensors["dropout_rng"])

    def step(self, step: int) -> tuple[dict[str, Tensor], bool]:
        """A batch of `batch_size` random labelled training voxels."""
        idx = torch.randint(0, len(self.y_train), (self.cfg.batch_size,), generator=self.gen)
        logits = self.refiner(self.x_train[idx])
        if self.p_train is not None:
            loss = torch.nn.functional.kl_div(logits.log_softmax(1), self.p_train[idx],
                                              reduction="batchmean")
        else:
            loss = torch.nn.functional.cross_entropy(logits, self.y_train[idx],
                                                     weight=self.weight)
        loss.backward()
        return {"loss": loss.detach()}, False

    def validate(self, step: int) -> dict[str, float] | None:
        if not self.val_sets:
            return None
        self.refiner.eval()
        with torch.no_grad():
            pred = torch.cat([torch.cat([self.refiner(f[i:i + 65536]).argmax(1)
                                         for i in range(0, len(f), 65536)])
                              if len(f) else torch.zeros(0, dtype=torch.int64)
                              for f, _, _ in self.val_sets])
        target = torch.cat([t for _, t, _ in self.val_sets])
        before = torch.cat([b for _, _, b in self.val_sets])
        m = {"miou": voxel_miou(pred, target),
             "accuracy": float((pred == target).float().mean()) if len(target) else 0.0,
             "miou_before": voxel_miou(before, target),
             "accuracy_before": float((before == target).float().mean())
             if len(target) else 0.0}
        if self.cfg.distill:
            teacher = torch.cat([self._teacher_probs(f).argmax(1) if len(f) else
                                 torch.zeros(0, dtype=torch.int64) for f, _, _ in self.val_sets])
            m["agreement"] = float((pred == teacher).float().mean()) if len(pred) else 0.0
            m["miou_teacher"] = voxel_miou(teacher, target)
        self.say(f"step {step}: val voxel mIoU {m['miou']:.1f} (before "
                 f"{m['miou_before']:.1f}), accuracy {m['accuracy']:.3f} "
                 f"({m['accuracy_before']:.3f})"
                 + (f", teacher's mIoU {m['miou_teacher']:.1f}, agreement "
                    f"{m['agreement']:.3f}" if self.cfg.distill else ""))
        return m

    def best_score(self, row: dict[str, float]) -> float | None:
        """The validation voxels' mIoU of the refined classes."""
        return row.get("miou")

    def final_model(self) -> tuple[nn.Module, ModelConfig, dict[str, Any]]:
        """With `join_init_refiner`: the network with init's refiner and the trained one
        joined (`join_refiners`; the stage's model becomes that network: the trainer asks
        once, after the last checkpoint); else the trained network."""
        if self.init_refiner is None or self.cfg.distill:
            return self.model, self.model_config, \
                {"distilled_from_init_refiner": True} if self.cfg.distill else {}
        joined = join_refiners([self.init_refiner, self.refiner])
        self.model.refiner = joined
        self.model_config = dataclasses.replace(self.model_config, refiner=joined.config)
        self.model.config = self.model_config
        return self.model, self.model_config, {"joined_with_init_refiner": True}


def train_refiner(cfg: RefinerTrainConfig, say: Callable[[str], None] | None = None
                  ) -> TrainResult:
    """Train the scene refiner; see the module docstring.

    Args:
        say: progress messages (scenes, a line per log row, validations; default:
            logging at INFO).
    Raises:
        DataError: unusable data (no usable training scene included);
        CheckpointError: an unusable init or resume file.
    """
    return run_training(cfg.run_settings(), lambda ctx: RefinerStage(cfg, ctx), say)
