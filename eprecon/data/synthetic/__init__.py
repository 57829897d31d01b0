"""Synthetic indoor scenes in ScanNet's exported layout, with exact ground truth.

    generate_scene(out_dir, scene_index, frames, seed, preset) -> Path
    generate_dataset(out, scenes, frames, seed, preset, workers, progress=True) -> list[Path]

A scene is a random room (rectangular or L-shaped) with doors, windows and furniture of
the ScanNet-20 thing classes built from boxes and cylinders (`layout`), procedural
materials drawn independently of class (`materials`), a handheld-like camera walk
(`trajectory`) and embree ray casting (`render`). Files follow ScanNet's export
(`writer`) so one reader serves real and generated data; `scene.json` holds the exact
description, from which `scene_sdf` / `scene_labels_at` give exact ground truth.

Everything is a pure function of (seed, scene_index, preset, frames): each stage draws from
its own `numpy.random.SeedSequence(seed, spawn_key=(scene_index, stage))`, so results are
identical bit for bit whatever the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from eprecon.data.keyframes import select_keyframes
from eprecon.data.synthetic import writer
from eprecon.data.synthetic.layout import LayoutConfig, build_scene, drop_object
from eprecon.data.synthetic.render import (
    Photometric,
    RenderConfig,
    Renderer,
    draw_camera_look,
    draw_photometric,
    random_lights,
    vertex_colors,
    white_balance_gains,
)
from eprecon.data.synthetic.scene import (
    Scene,
    scene_labels_at,
    scene_mesh,
    scene_sdf,
    surface_table,
)
from eprecon.data.synthetic.trajectory import TrajectoryConfig, TrajectoryError, make_trajectory
from eprecon.data.synthetic.writer import load_scene as _load
from eprecon.data.synthetic.writer import scene_name
from eprecon.geometry.camera import Intrinsics

__all__ = [
    "PRESETS",
    "Scene",
    "SyntheticConfig",
    "build_scene_description",
    "generate_dataset",
    "generate_scene",
    "get_preset",
    "load_scene",
    "scene_labels_at",
    "scene_mesh",
    "scene_sdf",
]

# Seed-sequence stages (the second spawn-key entry); never renumber: it changes data.
_STAGE_LAYOUT, _STAGE_LOOK, _STAGE_TRAJ, _STAGE_INTR, _STAGE_NOISE, _STAGE_PHOTO = range(6)


@dataclass(frozen=True)
class SyntheticConfig:
    """One preset of the generator.

    Attributes:
        name: the preset's registry name (recorded in scene.json).
        frames: default frames per scene.
        width, height: image size, pixels (ScanNet: 640 x 480).
        focal_px: nominal fx = fy, pixels at 640 px width (scaled with `width`).
        focal_jitter: relative standard deviation of the focal length per scene (a
            fraction: 0.01 is 1 %).
        principal_jitter_px: standard deviation of cx, cy from the image centre, pixels
            at 640 px width (scaled with `width`).
        mesh_max_edge_m: longest mesh edge, metres (vertex label density).
        video: write video.mp4.
        keyframes_only: walk `frames` frames but render and write only those the keyframe
            rule (15 deg / 0.1 m) selects, under their original frame ids (ScanNet exports
            number frames with gaps too). Training reads only keyframes, so this makes a
            training set about 4x faster to make and smaller, with the same camera motion.
        layout, trajectory, render: how rooms are drawn (`LayoutConfig`), how the camera
            moves (`TrajectoryConfig`), how images are formed (`RenderConfig`).
    """

    name: str
    frames: int = 300
    width: int = 640
    height: int = 480
    focal_px: float = 577.87
    focal_jitter: float = 0.01
    principal_jitter_px: float = 1.0
    mesh_max_edge_m: float = 0.1
    video: bool = True
    keyframes_only: bool = False
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


PRESETS: dict[str, SyntheticConfig] = {
    # For tests and smoke runs: small rooms, few objects, few frames, full resolution.
    "tiny": SyntheticConfig("tiny", frames=6,
                            layout=LayoutConfig(side_m=(3.0, 5.0), objects=(5, 8))),
    "default": SyntheticConfig("default"),
    # What the shipped model trains on: more L-shaped rooms, fuller rooms, longer walks.
    "train": SyntheticConfig("train", frames=400, keyframes_only=True, video=False,
                             layout=LayoutConfig(l_shape_prob=0.45, objects=(8, 25))),
    # "train" with a real camera's looks (white balance and its drift, tone curves,
    # glossy highlights, shake, JPEG) and upper cabinets over kitchen counters: for
    # models that must work on real video.
    "train_photo": SyntheticConfig("train_photo", frames=400, keyframes_only=True,
                                   video=False,
                                   layout=LayoutConfig(l_shape_prob=0.45, objects=(8, 25),
                                                       wall_cabinet_prob=0.7),
                                   render=RenderConfig(photometric=Photometric())),
}


def get_preset(preset: str | SyntheticConfig) -> SyntheticConfig:
    """A preset by name (see `PRESETS`) or a config given directly."""
    if isinstance(preset, SyntheticConfig):
        return preset
    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    return PRESETS[preset]


def _rng(seed: int, scene_index: int, *stage: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(scene_index, *stage)))


def scene_intrinsics(cfg: SyntheticConfig, seed: int, scene_index: int) -> Intrinsics:
    """The scene's camera (ScanNet-like, slightly varied per scene)."""
    rng = _rng(seed, scene_index, _STAGE_INTR)
    s = cfg.width / 640.0
    f = cfg.focal_px * s * (1.0 + cfg.focal_jitter * float(np.clip(rng.normal(), -2.5, 2.5)))
    cx = (cfg.width - 1) / 2 + cfg.principal_jitter_px * s * float(rng.normal())
    cy = (cfg.height - 1) / 2 + cfg.principal_jitter_px * s * float(rng.normal())
    return Intrinsics(f, f, cx, cy, cfg.width, cfg.height)


def build_scene_description(seed: int, scene_index: int, preset: str | SyntheticConfig,
                            frames: int | None = None) -> tuple[Scene, np.ndarray]:
    """The scene and its camera path, without rendering.

    Returns:
        scene (with lights and camera look), world_from_cam (F, 4, 4) float64.
    """

    cfg = get_preset(preset)
    frames = cfg.frames if frames is None else int(frames)
    scene = None
    for attempt in range(20):
        rng = _rng(seed, scene_index, _STAGE_LAYOUT, attempt)
        scene = build_scene(rng, cfg.layout, seed, scene_index, cfg.name)
        if len(scene.objects) >= min(cfg.layout.objects[0], 3):
            break
    look_rng = _rng(seed, scene_index, _STAGE_LOOK)
    scene = replace(scene, lights=random_lights(scene, look_rng),
                    extras={**scene.extras, **draw_camera_look(scene, look_rng, cfg.render)})
    if cfg.render.photometric is not None:
        # A stream of its own: the scenes of presets without these effects stay as they
        # were.
        photo = draw_photometric(_rng(seed, scene_index, _STAGE_PHOTO), cfg.render.photometric)
        scene = replace(scene, extras={**scene.extras, **photo})
    # A room too cluttered to walk through loses its last-placed furniture until a
    # walkable loop exists.
    while True:
        try:
            poses = make_trajectory(scene, frames, _rng(seed, scene_index, _STAGE_TRAJ),
                                    cfg.trajectory)
            return scene, poses
        except TrajectoryError:
            # Wall-hung things (doors, windows, pictures, curtains) never block the walk.
            movable = [o for o in scene.objects if o.label not in (8, 9, 11, 16, 28)]
            if not movable:
                raise
            scene = drop_object(scene, movable[-1].instance)


def generate_scene(out_dir: str | Path, scene_index: int, frames: int | None = None,
                   seed: int = 0, preset: str | SyntheticConfig = "default") -> Path:
    """Generate one scene into `out_dir/sceneNNNN_00` (atomically) and return its path.

    Args:
        out_dir: dataset folder. scene_index: NNNN. frames: None = the preset's count.
        seed: dataset seed. preset: a name in `PRESETS` or a `SyntheticConfig`.
    """

    cfg = get_preset(preset)
    frames = cfg.frames if frames is None else int(frames)
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    out_dir = Path(out_dir)
    name = writer.scene_name(scene_index)
    final = out_dir / name
    tmp = out_dir / f"{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    writer.make_dirs(tmp)

    scene, poses = build_scene_description(seed, scene_index, cfg, frames)
    k = scene_intrinsics(cfg, seed, scene_index)
    mesh = scene_mesh(scene, cfg.mesh_max_edge_m)
    table = surface_table(scene)
    renderer = Renderer(scene, mesh, table, cfg.render)

    km = writer.intrinsic_matrix(k)
    writer.write_matrix(tmp / "intrinsic" / "intrinsic_color.txt", km)
    writer.write_matrix(tmp / "intrinsic" / "intrinsic_depth.txt", km)
    writer.write_matrix(tmp / "intrinsic" / "extrinsic_color.txt", np.eye(4))
    writer.write_matrix(tmp / "intrinsic" / "extrinsic_depth.txt", np.eye(4))
    video = None
    if cfg.video:
        video = cv2.VideoWriter(str(tmp / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                30.0, (k.width, k.height))
    try:
        exposure = None
        if cfg.keyframes_only:
            frame_ids = [int(i) for i in select_keyframes(poses)]
        else:
            frame_ids = list(range(frames))
        gains = None
        for i in frame_ids:
            gains = white_balance_gains(scene, cfg.render.photometric,
                                        _rng(seed, scene_index, _STAGE_PHOTO, i), gains)
            view, exposure = renderer.render(poses[i], k, _rng(seed, scene_index, _STAGE_NOISE,
                                                               i), exposure, gains)
            writer.write_frame(tmp, i, view.rgb, view.depth_m, view.semantic, view.instance,
                               poses[i])
            if video is not None:
                video.write(np.ascontiguousarray(view.rgb[..., ::-1]))
    finally:
        if video is not None:
            video.release()
    writer.write_mesh(tmp, name, mesh, table, vertex_colors(renderer))
    (tmp / "scene.json").write_text(writer.finite_json(writer.scene_to_json(scene, k, frames)))
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return final


def _generate_one(args: tuple) -> str:
    out, index, frames, seed, preset = args
    return str(generate_scene(out, index, frames, seed, preset))


def generate_dataset(out: str | Path, scenes: int, frames: int | None = None, seed: int = 0,
                     preset: str | SyntheticConfig = "default", workers: int = 1,
                     progress: bool = True, skip_existing: bool = True) -> list[Path]:
    """Generate scenes 0..scenes-1 into `out`; returns their folders in index order.

    Scenes already complete in `out` are kept (a killed run resumes); half-written
    `*.tmp` folders are redone. `workers` > 1 uses processes; output is identical.
    """

    cfg = get_preset(preset)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    todo = [i for i in range(scenes)
            if not (skip_existing and (out / scene_name(i) / "scene.json").exists())]
    jobs = [(str(out), i, frames, seed, cfg) for i in todo]
    bar = tqdm(total=len(jobs), desc="scenes", unit="scene", disable=not progress)
    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                _generate_one(job)
                bar.update(1)
        else:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(_generate_one, job) for job in jobs]
                for fut in as_completed(futures):
                    fut.result()
                    bar.update(1)
    finally:
        bar.close()
    return [out / scene_name(i) for i in range(scenes)]


def load_scene(path: str | Path) -> Scene:
    """The exact `Scene` of a generated folder (or its scene.json)."""

    path = Path(path)
    return _load(path / "scene.json" if path.is_dir() else path)
