"""`eprecon demo`: a generated room, the whole pipeline on it (`pipeline.run.run`), its
metrics.

    result = demo(DemoConfig("out/demo"), print)

The scene is generated once into `out_dir/scene/scene0000_00` and reused by later demos;
the run's outputs go to `out_dir`, beside `metrics.json` (the benchmark protocol) and
`metrics_seen.json` (the seen one).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eprecon.data.synthetic import generate_scene, get_preset
from eprecon.eval.evaluate import EvalConfig, EvalInputError, evaluate_many, write_metrics
from eprecon.model.checkpoint import CheckpointError, read_checkpoint
from pipeline.run import RunConfig, RunError, RunSummary, check_out_dir, run, shipped_checkpoint

# A generated room in ScanNet's layout at the size the `cpu` preset works at.
DEMO_FRAMES = 120
DEMO_SEED = 0
DEMO_SIZE = (320, 240)


@dataclass(frozen=True)
class DemoConfig:
    """`eprecon demo`: a generated room, the whole pipeline, its metrics.

    Attributes:
        out_dir: outputs; the scene goes to `out_dir/scene/scene0000_00` (kept and
            reused by later demos).
        checkpoint: the weights; None: the shipped ones.
        frames, seed, size: the generated walk (default 120 frames, seed 0, 320 x 240,
            the `cpu` preset's input size).
        progress: bars and step lines on stderr; None: when stderr is a terminal.
    """

    out_dir: str | Path = "out/demo"
    checkpoint: str | Path | None = None
    frames: int = DEMO_FRAMES
    seed: int = DEMO_SEED
    size: tuple[int, int] = DEMO_SIZE
    progress: bool | None = None


@dataclass
class DemoResult:
    """The demo's run, its scene and its metrics: {protocol: its `metrics.json` row},
    for the benchmark protocol (`metrics.json`) and the seen one (`metrics_seen.json`)."""

    run: RunSummary
    scene_dir: Path
    metrics: dict[str, dict[str, Any]]
    metrics_paths: dict[str, Path]
    seconds: dict[str, float]


def demo_scene(root: Path, frames: int, seed: int, size: tuple[int, int]) -> Path:
    """The demo's scene folder, generated unless it is already there (generation is
    atomic, so a folder that exists is complete)."""
    scene = root / "scene0000_00"
    if (scene / "scene.json").is_file():
        return scene
    preset = dataclasses.replace(get_preset("default"), width=size[0], height=size[1])
    return generate_scene(root, 0, frames=frames, seed=seed, preset=preset)


def demo(config: DemoConfig, say: Any = None) -> DemoResult:
    """Generate (or reuse) the demo scene, run the pipeline on it, evaluate the result.

    Args:
        say: called with one line per step (e.g. `print`); None: quiet.
    Raises:
        RunError: see `run`; the weights are checked before the scene is generated.
    """
    say = say or (lambda line: None)
    out = Path(config.out_dir)
    check_out_dir(out)
    checkpoint = Path(config.checkpoint) if config.checkpoint is not None \
        else shipped_checkpoint()
    if config.checkpoint is None and not checkpoint.is_file():
        raise RunError(f"{checkpoint}: the shipped weights are not available yet (not "
                       f"trained or not installed); pass --checkpoint FILE")
    try:
        read_checkpoint(checkpoint)
    except CheckpointError as err:
        raise RunError(str(err)) from None
    seconds = {}
    t0 = time.perf_counter()
    try:
        (out / "scene").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RunError(f"--out {out}: cannot write there ({err.strerror or err})") from None
    say(f"scene: {config.frames} frames at {config.size[0]}x{config.size[1]} in "
        f"{out / 'scene'} (generated once, then reused)")
    scene = demo_scene(out / "scene", config.frames, config.seed, config.size)
    seconds["scene_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say(f"running the pipeline with {checkpoint}")
    summary = run(RunConfig(scene, out, checkpoint=checkpoint, progress=config.progress))
    seconds["run_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("evaluating against the scene's ground truth")
    # The walk sees about half of the room's surfaces: the seen protocol scores what it
    # could have reconstructed, the benchmark protocol the whole room.
    rows, paths = {}, {}
    for protocol, name in (("benchmark", "metrics.json"), ("seen", "metrics_seen.json")):
        eval_config = EvalConfig(protocol=protocol)
        try:
            evaluations, pooled = evaluate_many([(out, scene)], eval_config)
        except EvalInputError as err:
            raise RunError(str(err)) from None
        paths[protocol] = write_metrics(out / name, evaluations, pooled, eval_config)
        rows[protocol] = evaluations[0].row
    seconds["eval_s"] = time.perf_counter() - t0
    return DemoResult(summary, scene, rows, paths, seconds)


def metrics_line(rows: dict[str, dict[str, Any]]) -> str:
    """The demo's table: one line per label protocol ({protocol: metrics row}) with
    F-score (and the precision and recall behind it), mIoU, AP50 and PQ."""
    def fmt(row: dict[str, Any], key: str, spec: str) -> str:
        v = row.get(key)
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) \
            else spec.format(v)

    keys = [("F-score", "fscore", "{:.3f}"), ("Prec", "precision", "{:.3f}"),
            ("Rec", "recall", "{:.3f}"), ("mIoU", "miou", "{:.1f}"),
            ("AP50", "ap50", "{:.3f}"), ("PQ", "pq", "{:.1f}")]
    header = ["protocol", *(h for h, _, _ in keys)]
    body = [[protocol, *(fmt(row, k, spec) for _, k, spec in keys)]
            for protocol, row in rows.items()]
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "  ".join([cells[0].ljust(widths[0]),
                          *(c.rjust(w) for c, w in zip(cells[1:], widths[1:]))])

    head = line(header)
    body_text = "\n".join(line(r) for r in body)
    return (f"{head}\n{body_text}\n(mIoU, PQ in percent; F-score at 5 cm, Atlas protocol; "
            f"labels on every ground-truth vertex (benchmark) or on those the walk saw "
            f"(seen))")
