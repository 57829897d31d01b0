"""Running the trained network over a posed sequence: fragments in, a panoptic scene out.

    net = load_model("weights/eprecon_cpu.safetensors")
    out = reconstruct_sequence(net, views)           # views: posed keyframe images
    save_prediction("pred/scene0000_00", out.mesh, out.instances)

The same steps the streaming runtime runs as stages (`pipeline/`), in one function, for
offline evaluation, validation during training and tests:

1. keyframes (15 deg OR 0.1 m) and fragments of 9 keyframes (`eprecon.data.keyframes`);
   each keyframe's depth from its neighbouring frames by a plane sweep
   (`eprecon.geometry.mvs`; `InferenceConfig.mvs`), unless a sensor gives it;
2. each fragment's FBV (`fragment_volume`, floor at `fbv_z_min_m` when +z is up);
3. the network in eval mode without autograd: backbone, depth prior, coarse-to-fine
   reconstruction fused with the scene's GRU state, panoptic head (`predict_fragment`);
4. the fragment fused into the global scene (`eprecon.fusion.fuse`), instances merged;
5. at the end, the scene mesh with per-vertex class and instance, and the instance list.

Nothing here drops voxels: the training-time caps of `ReconConfig` are off in eval mode.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch

from eprecon.config import check_choices
from eprecon.data.frames import on_colour_grid
from eprecon.data.keyframes import make_fragments, select_keyframes
from eprecon.fusion.mesh import extract_scene_mesh
from eprecon.fusion.online import empty_published, publish
from eprecon.fusion.scene import FragmentResult, SceneConfig, SceneState, empty_scene, fuse
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.mvs import MvsConfig, view_depth
from eprecon.geometry.volume import VoxelGrid, fragment_volume
from eprecon.model.checkpoint import load_checkpoint
from eprecon.model.network import EPRecon, NetworkOutput
from eprecon.model.types import FragmentInput, ReconState

__all__ = [
    "FragmentPrediction",
    "InferenceConfig",
    "SceneOutput",
    "View",
    "fragment_input",
    "fragment_result",
    "instance_list",
    "load_model",
    "predict_fragment",
    "reconstruct_sequence",
    "resize_view",
    "with_plane_sweep_depth",
]


@dataclass(frozen=True)
class View:
    """One posed image.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        intrinsics: the image's pinhole intrinsics (pixels).
        world_from_cam: (4, 4) float64 rigid pose, metres, OpenCV camera axes.
        index: frame index in the input.
        depth_m: (Hd, Wd) float32 metres of a depth sensor, 0 = no measurement, or None
            (monocular input); depth_intrinsics: its camera's (None: the image's).
    """

    image: np.ndarray
    intrinsics: Intrinsics
    world_from_cam: np.ndarray
    index: int = 0
    depth_m: np.ndarray | None = None
    depth_intrinsics: Intrinsics | None = None


@dataclass(frozen=True)
class InferenceConfig:
    """How a sequence is cut and fused.

    Attributes:
        min_rotation_deg, min_translation_m: a frame is a keyframe when the camera
            turned by at least this many degrees or (`keyframe_rule` "and": and) moved
            by at least this many metres since the last keyframe (`select_keyframes`).
        keyframe_rule: "or" (the released code) or "and" (the paper's text).
        fragment_size: keyframes per fragment (the paper: 9).
        min_fragment_size: a shorter last fragment is kept when it has at least this
            many keyframes (`make_fragments`).
        fbv_z_min_m: world height of the FBV's floor, metres, when +z is up (None: the
            FBV centred on what the views see, for poses whose up axis is unknown; an
            option, not a default that depends on other fields).
        scene: the global scene's settings (voxel size must be the model's).
        bf16: run the network under bfloat16 autocast (CPU or CUDA).
        sensor_depth: give the network the views' sensor depth where they have one
            (`View.depth_m`; RGB-D input): the depth cue takes it instead of its
            prediction. False (default): monocular, whatever the input holds.
        mvs: monocular input: each keyframe's depth from its neighbouring frames by a
            plane sweep (`eprecon.geometry.mvs`), given to the network as measured depth
            (`with_plane_sweep_depth`); None: the network's own depth cue alone. Not used
            with `sensor_depth` (a sensor's depth is better).
    """

    min_rotation_deg: float = 15.0
    min_translation_m: float = 0.1
    keyframe_rule: Literal["or", "and"] = "or"
    fragment_size: int = 9
    min_fragment_size: int = 3
    fbv_z_min_m: float | None = -0.2
    scene: SceneConfig = field(default_factory=SceneConfig)
    bf16: bool = False
    sensor_depth: bool = False
    mvs: MvsConfig | None = field(default_factory=MvsConfig)

    def __post_init__(self) -> None:
        check_choices(self)

    @property
    def measured_depth(self) -> bool:
        """Whether the network gets depth maps with its views (a sensor's or the sweep's)."""
        return self.sensor_depth or self.mvs is not None


@dataclass
class FragmentPrediction:
    """One fragment through the network and into the scene."""

    index: int
    fbv: VoxelGrid
    frame_indices: list[int]
    output: NetworkOutput
    result: FragmentResult


@dataclass
class SceneOutput:
    """A whole sequence's result.

    Attributes:
        mesh: world-frame mesh with per-vertex NYU40 `labels` and `instances`.
        instances: {instance id: (NYU40 class, score)}.
        scene: the final fused scene.
        keyframes: frame indices of the keyframes; fragments: number of fragments.
    """

    mesh: Mesh
    instances: dict[int, tuple[int, float]]
    scene: SceneState
    keyframes: list[int]
    fragments: int


def load_model(path: str | Path, device: str | torch.device = "cpu",
               cue_tta: bool = True) -> EPRecon:
    """The network of one of our checkpoints (safetensors + JSON config), in eval mode.

    Args:
        cue_tta: keep the cue network's test-time augmentation as the config sets it
            (`MonoConfig.test_scales` / `test_flip`); False: each view once, at its size
            (faster, lower mIoU).
    Raises:
        CheckpointError: a missing file or one that is not ours.
    """


    net, _, _ = load_checkpoint(path, map_location=device)
    if not cue_tta and net.mono is not None:
        # The augmentation has no weights: only the configs change.
        mono = dataclasses.replace(net.mono.config, test_scales=(1.0,), test_flip=False)
        net.mono.config = mono
        net.config = dataclasses.replace(net.config, mono=mono)
    return net.eval()


def resize_view(image: np.ndarray, k: Intrinsics, size: tuple[int, int]
                ) -> tuple[np.ndarray, Intrinsics]:
    """(H, W, 3) uint8 image and its intrinsics resized to `size` = (h, w)."""

    h, w = size
    if (image.shape[0], image.shape[1]) == (h, w):
        return image, k
    # INTER_AREA averages the source pixels under each target pixel (no aliasing when
    # shrinking); it maps pixel edges to edges, as `Intrinsics.resized` assumes.
    interp = cv2.INTER_AREA if h < image.shape[0] else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interp), k.resized(w, h)


def fragment_input(views: Sequence[View], fbv: VoxelGrid, image_size: tuple[int, int],
                   fragment_index: int = 0, device: str | torch.device = "cpu",
                   sensor_depth: bool = False) -> FragmentInput:
    """The network's input for one fragment: images resized to `image_size` = (h, w),
    scaled to [0, 1], (V, 3, h, w) float32; intrinsics (V, 3, 3) of the resized images;
    poses (V, 4, 4) float32. With `sensor_depth`, the views' depth maps too, on the
    images' stride-4 grid (`FragmentInput.depth_m`; a view without one gives zeros, so
    the cue's predicted depth stands in there)."""
    if not views:
        raise ValueError("a fragment needs at least one view")
    images, ks = [], []
    for v in views:
        if v.image.ndim != 3 or v.image.shape[2] != 3:
            raise ValueError(f"frame {v.index}: image must be (H, W, 3), got {v.image.shape}")
        rgb, k = resize_view(v.image, v.intrinsics, image_size)
        images.append(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1))
        ks.append(k.matrix(torch.float32))
    imgs = torch.stack(images).float().div_(255.0)
    poses = torch.from_numpy(np.stack([np.asarray(v.world_from_cam, np.float64)
                                       for v in views])).float()
    depth = None
    if sensor_depth:
        size = (image_size[0] // 4, image_size[1] // 4)
        maps = [on_colour_grid(np.asarray(v.depth_m, np.float32), v.intrinsics,
                               v.depth_intrinsics or v.intrinsics, size)
                if v.depth_m is not None else np.zeros(size, np.float32) for v in views]
        depth = torch.from_numpy(np.stack(maps)).unsqueeze(1).to(device)
    return FragmentInput(imgs.to(device), torch.stack(ks).to(device), poses.to(device), fbv,
                         fragment_index, depth)


def _autocast(device: torch.device, bf16: bool) -> contextlib.AbstractContextManager:
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def predict_fragment(net: EPRecon, inp: FragmentInput, state: ReconState,
                     bf16: bool = False) -> tuple[NetworkOutput, ReconState]:
    """The whole network on one fragment, eval mode, no autograd. `state` is not changed."""
    if net.training:
        raise ValueError("predict_fragment needs the network in eval mode (net.eval())")
    device = inp.images.device
    with torch.no_grad(), _autocast(device, bf16):
        return net(inp, state)


def fragment_result(out: NetworkOutput, fbv: VoxelGrid, fragment_index: int
                    ) -> FragmentResult:
    """What the scene takes from a fragment's network output (the fine level + panoptic)."""
    if out.recon is None:
        raise ValueError("the network output has no reconstruction (stage depth_prior?)")
    return FragmentResult(fbv, out.recon.fine, out.panoptic, fragment_index)


def instance_list(scene: SceneState) -> dict[int, tuple[int, float]]:
    """{instance id: (NYU40 class, score)} of the instances the scene's voxels still carry."""
    table = scene.instances
    present = set(torch.unique(scene.instance).tolist()) if scene.num_voxels else set()
    return {int(i): (int(c), float(s))
            for i, c, s in zip(table.ids.tolist(), table.labels.tolist(),
                               table.scores.tolist()) if int(i) in present and int(i) > 0}


def keyframe_windows(views: Sequence[View], config: InferenceConfig) -> list[list[View]]:
    """The fragments of a posed sequence: lists of keyframes, in order."""
    if not views:
        return []
    poses = np.stack([np.asarray(v.world_from_cam, np.float64) for v in views])
    kf = select_keyframes(poses, config.min_rotation_deg, config.min_translation_m,
                          config.keyframe_rule)
    return [[views[int(i)] for i in frag]
            for frag in make_fragments(kf, config.fragment_size, config.min_fragment_size)]


def with_plane_sweep_depth(views: Sequence[View], windows: Sequence[Sequence[View]],
                           mvs: MvsConfig) -> list[list[View]]:
    """The windows' keyframes with `View.depth_m` from a plane sweep over their neighbours
    in `views` (the whole posed sequence, in order; `eprecon.geometry.mvs.view_depth`);
    a keyframe without a usable neighbour gets no depth (None). Any depth the views held
    is replaced."""


    position = {id(v): i for i, v in enumerate(views)}
    poses = np.stack([np.asarray(v.world_from_cam, np.float64) for v in views])
    images = [v.image for v in views]
    ks = [v.intrinsics for v in views]
    out = []
    for window in windows:
        new = []
        for v in window:
            if id(v) not in position:
                raise ValueError(f"keyframe {v.index} is not one of the sequence's views")
            got = view_depth(images, ks, poses, position[id(v)], mvs)
            depth, k = got if got is not None else (None, None)
            new.append(dataclasses.replace(v, depth_m=depth, depth_intrinsics=k))
        out.append(new)
    return out


def window_fbv(window: Sequence[View], net: EPRecon, config: InferenceConfig) -> VoxelGrid:
    """The FBV of a window of keyframes (the model's voxel size and dims)."""
    mc = net.config
    k0 = window[0].intrinsics
    ks = [v.intrinsics if (v.intrinsics.width, v.intrinsics.height) == (k0.width, k0.height)
          else v.intrinsics.resized(k0.width, k0.height) for v in window]
    poses = torch.from_numpy(np.stack([np.asarray(v.world_from_cam, np.float64)
                                       for v in window]))
    return fragment_volume(poses, torch.stack([k.matrix(torch.float64) for k in ks]),
                           (k0.height, k0.width), mc.max_depth_m, mc.voxel_size_m,
                           mc.fbv_dims, 8, config.fbv_z_min_m)


def iter_fragments(net: EPRecon, windows: Iterable[Sequence[View]],
                   config: InferenceConfig = InferenceConfig(),
                   device: str | torch.device = "cpu"
                   ) -> Iterable[tuple[FragmentPrediction, SceneState]]:
    """Run and fuse fragment after fragment; yields each prediction and the scene so far."""
    device = torch.device(device)
    scene = empty_scene(config.scene)
    state = ReconState()
    for index, window in enumerate(windows):
        fbv = window_fbv(window, net, config)
        inp = fragment_input(window, fbv, net.config.image_size, index, device,
                             config.measured_depth)
        out, state = predict_fragment(net, inp, state, config.bf16)
        result = fragment_result(out, fbv, index)
        scene, _ = fuse(scene, result)
        yield FragmentPrediction(index, fbv, [v.index for v in window], out, result), scene


def reconstruct_sequence(net: EPRecon, views: Sequence[View],
                         config: InferenceConfig = InferenceConfig(),
                         device: str | torch.device = "cpu") -> SceneOutput:
    """A posed sequence (all frames, in order) to a labelled scene mesh and instances."""
    windows = keyframe_windows(views, config)
    if config.mvs is not None and not config.sensor_depth:
        windows = with_plane_sweep_depth(views, windows, config.mvs)
    scene = empty_scene(config.scene)
    published = empty_published(config.scene)
    n = 0
    for pred, fused in iter_fragments(net, windows, config, device):
        scene, n = fused, n + 1
        # As the runtime does: published after every fragment, so that the instance ids
        # are the ones a viewer saw.
        published = publish(published, scene, pred.index, net.refiner)
    scene = published.scene
    mesh = extract_scene_mesh(scene)
    keyframes = [v.index for w in windows for v in w]
    return SceneOutput(mesh, instance_list(scene), scene, keyframes, n)


def views_of_reader(reader: Iterable, max_frames: int | None = None) -> list[View]:
    """The posed frames of a `eprecon.data.readers` sequence as `View`s (frames without a
    pose are skipped)."""
    out: list[View] = []
    for frame in reader:
        if frame.world_from_cam is None:
            continue
        out.append(View(frame.image, frame.intrinsics, frame.world_from_cam, frame.index,
                        frame.depth_m, frame.depth_intrinsics))
        if max_frames is not None and len(out) >= max_frames:
            break
    return out
