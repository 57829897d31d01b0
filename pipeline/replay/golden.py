"""The golden recording: `recordings/golden/` holds a recording of a generated tiny
scene made with a tiny seeded checkpoint (`make_golden`, `eprecon replay
--regenerate-golden`); see `recordings/README.md`."""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pipeline.replay.recording import ReplayError, content_digest
from pipeline.run import RunConfig, RunError, repo_root, run

# The golden recording: a generated tiny room through the tiny model preset.
GOLDEN_DIR = Path("recordings") / "golden"
GOLDEN_RECORDING = "recording.mcap"
GOLDEN_CHECKPOINT = "tiny.safetensors"
GOLDEN_FRAMES = 100  # 23 keyframes: fragments of 9, 9 and 5, none empty
GOLDEN_SIZE = (64, 48)  # width, height: the tiny model's input size, so ~2 MB in all
GOLDEN_SCENE_SEED = 3  # seeds 0-2 walk out of the tiny FBVs (an empty fragment)
GOLDEN_NET_SEED = 2


def golden_network(seed: int = GOLDEN_NET_SEED) -> Any:
    """The golden's network: the tiny preset, randomly initialised from `seed` but
    pushed to produce output everywhere (every voxel occupied, TSDFs of both signs so
    there is a surface, every query a chair so there are instances), as the tests'
    `tiny_network`."""

    # The model and the scene generator (scipy) are imported where a golden is built:
    # `eprecon diff` imports `pipeline.replay` without either.
    from eprecon.model.network import EPRecon
    from eprecon.model.presets import get_preset

    tiny = get_preset("tiny")
    # Drawn without the cues and the voxel semantic head, then widened for them (zero
    # depth-cue inputs, see `EPRecon.widen_weights`; the semantic heads drawn apart): the
    # levels' and queries' random weights, and so the golden's surfaces and instances, do
    # not depend on whether the preset has them; their heads still run.
    plain = dataclasses.replace(
        tiny, recon=dataclasses.replace(tiny.recon, depth_cue=False),
        panoptic=dataclasses.replace(tiny.panoptic, semantic_weight=0.0, semantic_cue=False,
                                     semantic_from="queries"))
    torch.manual_seed(seed)
    net = EPRecon(plain).eval()
    if plain != tiny:
        with torch.random.fork_rng():  # the draws below stay those of `seed`
            widened = EPRecon(tiny).eval()
        widened.load_state_dict(widened.widen_weights(net.state_dict(), plain), strict=False)
        net = widened
    with torch.no_grad():
        for level in net.recon.levels:
            level.occ_head[-1].weight.zero_()
            level.occ_head[-1].bias.fill_(2.0)
            level.tsdf_head[-1].weight.normal_(0.0, 3.0)
            level.tsdf_head[-1].bias.zero_()
        net.depth_prior.head[-1].bias.fill_(10.0)
        net.panoptic.class_head.weight.zero_()
        net.panoptic.class_head.bias.zero_()
        net.panoptic.class_head.bias[4] = 8.0  # ScanNet-20 training id 4: chair
    return net


def golden_dir() -> Path:
    """`recordings/golden` of this checkout."""
    return repo_root() / GOLDEN_DIR


@dataclass(frozen=True)
class GoldenResult:
    """What `make_golden` wrote: name -> (path, bytes, content digest before (None: no
    such file), content digest after); see `content_digest`."""

    out_dir: Path
    files: dict[str, tuple[Path, int, str | None, str]]
    summary: dict[str, Any]


def _digest_or_none(path: Path) -> str | None:
    """The content digest of an earlier golden file; None when absent or unreadable
    (a regeneration replaces it either way)."""
    if not path.is_file():
        return None
    try:
        return content_digest(path)
    except Exception:  # a damaged earlier golden is what regeneration is for
        return None


def make_golden(out_dir: str | Path | None = None) -> GoldenResult:
    """Make the golden recording: a generated tiny room (`GOLDEN_FRAMES` frames at
    `GOLDEN_SIZE`, seed `GOLDEN_SCENE_SEED`, the synthetic `tiny` preset) through the
    whole pipeline (sync, 1 thread, no .rrd) with `golden_network()` saved as the tiny
    checkpoint. Writes `recording.mcap`, `summary.json` (its checkpoint relative:
    `tiny.safetensors`) and `tiny.safetensors` into `out_dir` (default:
    `recordings/golden`), replacing what is there. Deterministic: the same code makes the
    same tensors."""
    from eprecon.data.synthetic import generate_scene, get_preset
    from eprecon.model.checkpoint import save_checkpoint

    out = Path(out_dir) if out_dir is not None else golden_dir()
    with tempfile.TemporaryDirectory(prefix="eprecon-golden-") as tmp:
        work = Path(tmp)
        preset = dataclasses.replace(get_preset("tiny"), width=GOLDEN_SIZE[0],
                                     height=GOLDEN_SIZE[1])
        scene = generate_scene(work / "scene", 0, frames=GOLDEN_FRAMES,
                               seed=GOLDEN_SCENE_SEED, preset=preset)
        net = golden_network()
        ckpt = save_checkpoint(work / GOLDEN_CHECKPOINT, net, net.config)
        try:
            result = run(RunConfig(scene, work / "run", checkpoint=ckpt, sync=True, threads=1,
                                   record="full",
                                   rrd=False, progress=False, handle_sigint=False))
        except RunError as err:
            raise ReplayError(f"the golden run failed: {err}") from None
        summary = dict(result.summary)
        summary.update(checkpoint=GOLDEN_CHECKPOINT, out=".",
                       input=f"generated: synthetic 'tiny' preset, {GOLDEN_FRAMES} frames at "
                             f"{GOLDEN_SIZE[0]}x{GOLDEN_SIZE[1]}, seed {GOLDEN_SCENE_SEED} "
                             f"(pipeline.replay.make_golden)")
        (work / "run" / "summary.json").write_text(json.dumps(summary, indent=1) + "\n",
                                                   encoding="utf-8")
        out.mkdir(parents=True, exist_ok=True)
        files = {}
        for name, src in ((GOLDEN_RECORDING, work / "run" / "recording.mcap"),
                          ("summary.json", work / "run" / "summary.json"),
                          (GOLDEN_CHECKPOINT, ckpt)):
            dst = out / name
            before, after = _digest_or_none(dst), content_digest(src)
            # A file meaning the same is left as it is: the golden checkpoint's bytes are
            # also a test's file of the first config version (`tests/model/test_migrate.py`).
            if before != after:
                tmp_dst = out / f".{name}.tmp"
                shutil.copyfile(src, tmp_dst)
                tmp_dst.replace(dst)
            files[name] = (dst, dst.stat().st_size, before, after)
    return GoldenResult(out, files, summary)
