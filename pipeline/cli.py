"""The `eprecon` command line: one parser, one subcommand per user job.

Subcommands are registered in `_SUBCOMMANDS`; each has a `configure(parser)` that adds its
arguments and a `run(args) -> int` that returns the exit code. Nothing here runs at import
time, and heavy imports (torch, the model) happen inside `run` so that `--help` is fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2, no traceback."""


@dataclass(frozen=True)
class Subcommand:
    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


def _configure_demo(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    parser.add_argument("--checkpoint", default=None, metavar="F",
                        help="weights (default: the shipped weights/eprecon_cpu.safetensors)")


def _run_demo(args: argparse.Namespace) -> int:
    from pipeline.demo import DemoConfig, demo, metrics_line
    from pipeline.run import RunError

    def say(line: str) -> None:
        print(f"eprecon demo: {line}", file=sys.stderr)

    try:
        result = demo(DemoConfig(out_dir=args.out, checkpoint=args.checkpoint), say)
    except RunError as err:
        if err.kind == "stage":
            print(f"eprecon demo: error: {err}", file=sys.stderr)
            return 1
        raise UserError(str(err)) from None
    out = result.run.out_dir
    for w in result.run.warnings:
        say(f"warning: {w}")
    s = result.run.summary
    t = result.seconds
    print(f"scene:   {result.scene_dir} ({s['frames']} frames, {s['keyframes']} keyframes, "
          f"{s['fragments']} fragments)")
    print(f"outputs: {out}/ (mesh.ply, instances.json, scannet/, poses.txt, summary.json, "
          f"metrics.json, metrics_seen.json, recording.rrd, recording.mcap)")
    print(f"time:    scene {t['scene_s']:.0f} s, pipeline {t['run_s']:.0f} s "
          f"({s['keyframes_per_s']:.2f} keyframes/s), evaluation {t['eval_s']:.0f} s")
    print()
    print(metrics_line(result.metrics))
    print()
    print(f"open the recording: rerun {out / 'recording.rrd'}")
    return 130 if result.run.interrupted else 0


def _configure_run(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `_run_run`, as for make-data: every bad argument is one line.
    parser.add_argument("input", nargs="?", default=None, metavar="INPUT",
                        help="a video file, a dataset folder, or an MCAP recording of ours")
    parser.add_argument("--out", default=None, metavar="DIR", help="output folder (required)")
    parser.add_argument("--poses", default=None, metavar="F",
                        help="poses: a text file with one camera-to-world 4x4 per line (16 "
                             "numbers, row-major), a ScanNet pose folder, a .log, a TUM "
                             "trajectory, a COLMAP model or a dataset (default: the input's "
                             "own, else structure from motion)")
    parser.add_argument("--intrinsics", default=None, metavar="F",
                        help="a 3x3 or 4x4 matrix text file, or fx,fy,cx,cy (inputs without "
                             "their own; default: a 60 deg field-of-view guess)")
    parser.add_argument("--checkpoint", default=None, metavar="F",
                        help="weights (default: the shipped weights/eprecon_cpu.safetensors)")
    parser.add_argument("--camera-height", default="1.5", metavar="M",
                        help="structure from motion: the cameras' height above the floor, "
                             "which sets the scale (default: 1.5)")
    parser.add_argument("--scale", default=None, metavar="S",
                        help="metres per unit of the poses (replaces --camera-height)")
    parser.add_argument("--sync", action="store_true",
                        help="run the stages in order in one thread (debugging)")
    parser.add_argument("--threads", default=None, metavar="N", help="torch threads")
    parser.add_argument("--no-rrd", action="store_true", help="do not write recording.rrd")
    parser.add_argument("--no-mcap", action="store_true", help="do not write recording.mcap")
    parser.add_argument("--bf16", action="store_true",
                        help="run the network under bfloat16 autocast")
    parser.add_argument("--sensor-depth", action="store_true",
                        help="RGB-D: a dataset's depth images replace the depth cue's "
                             "prediction where they measured (needs metric poses; default: "
                             "monocular, whatever the input holds)")
    parser.add_argument("--no-mvs", action="store_true",
                        help="monocular input without the keyframes' plane-sweep depth from "
                             "their neighbouring frames (the network's own depth cue alone)")
    parser.add_argument("--no-cue-tta", action="store_true",
                        help="run the cue network once per view, without the test-time "
                             "augmentation a checkpoint's config may set "
                             "(MonoConfig.test_scales / test_flip; the shipped file sets "
                             "none)")
    parser.add_argument("--keep-intrinsics", action="store_true",
                        help="use the focal length as given; by default a run with metric "
                             "poses and monocular depth checks it against the first "
                             "frames' photo-consistency and uses a clearly better one "
                             "(summary.json: focal_check)")
    parser.add_argument("--overlap-model", action="store_true",
                        help="let the model stages of consecutive fragments compute at "
                             "once (default: one at a time, each with every torch thread)")
    parser.add_argument("--torch-profile", action="store_true",
                        help="also write DIR/trace.json, a Chrome trace (torch.profiler) of "
                             "one fragment through the model stages")


def _run_run(args: argparse.Namespace) -> int:
    if not args.input:
        raise UserError("INPUT is required (a video file, a dataset folder or a recording)")
    if not args.out:
        raise UserError("--out is required")
    camera_height = _parse_positive_float("camera-height", args.camera_height)
    scale = None if args.scale is None else _parse_positive_float("scale", args.scale)
    threads = None if args.threads is None else _parse_int("threads", args.threads, 1)

    import os

    from pipeline.run import RunConfig, RunError, run

    # FFmpeg prints its own complaints about a broken video ("moov atom not found") on
    # stderr, beside our one-line error; the reader reports skipped frames itself.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    config = RunConfig(input=args.input, out_dir=args.out, poses=args.poses,
                       intrinsics=args.intrinsics, checkpoint=args.checkpoint,
                       camera_height_m=camera_height, scale=scale, sync=args.sync,
                       threads=threads, rrd=not args.no_rrd, mcap=not args.no_mcap,
                       bf16=args.bf16, torch_profile=args.torch_profile,
                       overlap_model=args.overlap_model, sensor_depth=args.sensor_depth,
                       mvs=not args.no_mvs, cue_tta=not args.no_cue_tta,
                       check_focal=not args.keep_intrinsics)
    try:
        result = run(config)
    except RunError as err:
        if err.kind == "stage":
            print(f"eprecon run: error: {err}", file=sys.stderr)
            return 1
        raise UserError(str(err)) from None
    for w in result.warnings:
        print(f"eprecon run: warning: {w}", file=sys.stderr)
    s = result.summary
    print(f"{s['frames']} frames ({s['skipped_frames']} skipped), {s['keyframes']} keyframes, "
          f"{s['fragments']} fragments in {s['wall_s']:.1f} s ({s['keyframes_per_s']:.2f} "
          f"keyframes/s, peak {s['peak_rss_mb']:.0f} MB); poses: {s['pose_source']}")
    print(f"wrote {result.out_dir}/: " + ", ".join(sorted(result.files)))
    if "recording.rrd" in result.files:
        print(f"open the recording: rerun {result.files['recording.rrd']}")
    return 130 if result.interrupted else 0


def _configure_info(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int, default=None, help="torch threads to report with")


def _run_info(args: argparse.Namespace) -> int:
    import platform

    import numpy
    import torch

    import eprecon

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(f"eprecon {eprecon.__version__}")
    print(f"python {platform.python_version()} on {platform.machine()}")
    print(f"torch {torch.__version__} (threads {torch.get_num_threads()}), "
          f"numpy {numpy.__version__}")
    print(f"cuda available: {torch.cuda.is_available()}")
    return 0


def _configure_make_data(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `_run_make_data` so that every bad argument is one UserError
    # line (argparse's own errors print the usage too).
    parser.add_argument("--out", default=None, help="output folder (required)")
    parser.add_argument("--scenes", default=None, help="number of scenes (required)")
    parser.add_argument("--frames", default=None,
                        help="frames per scene (default: the preset's)")
    parser.add_argument("--seed", default="0", help="dataset seed (default: 0)")
    parser.add_argument("--preset", default="default",
                        help="tiny, default or train (default: default)")
    parser.add_argument("--workers", default="1", help="parallel processes (default: 1)")


def _parse_int(name: str, text: str | None, minimum: int) -> int:
    if text is None:
        raise UserError(f"--{name} is required")
    try:
        value = int(text)
    except ValueError:
        raise UserError(f"--{name} must be an integer, got {text!r}") from None
    if value < minimum:
        raise UserError(f"--{name} must be >= {minimum}, got {value}")
    return value


def _run_make_data(args: argparse.Namespace) -> int:
    from pathlib import Path

    if not args.out:
        raise UserError("--out is required")
    scenes = _parse_int("scenes", args.scenes, 1)
    frames = None if args.frames is None else _parse_int("frames", args.frames, 1)
    seed = _parse_int("seed", args.seed, 0)
    workers = _parse_int("workers", args.workers, 1)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")

    from eprecon.data.synthetic import PRESETS, generate_dataset

    if args.preset not in PRESETS:
        raise UserError(f"unknown --preset {args.preset!r}; choose from {', '.join(PRESETS)}")
    paths = generate_dataset(out, scenes, frames=frames, seed=seed, preset=args.preset,
                             workers=workers, progress=True)
    print(f"wrote {len(paths)} scenes to {out}")
    return 0


def _configure_make_gt(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `_run_make_gt`, as for make-data: every bad argument is one line.
    parser.add_argument("--data", default=None,
                        help="dataset folder holding scene folders (required)")
    parser.add_argument("--out", default=None,
                        help="write OUT/SCENE/ (and OUT/splits.json) instead of SCENE/gt/")
    parser.add_argument("--workers", default="1", help="parallel processes (default: 1)")
    parser.add_argument("--voxel-size-m", default="0.04",
                        help="finest voxel, metres; levels are 4x, 2x, 1x (default: 0.04)")
    parser.add_argument("--fragment-size", default="9",
                        help="keyframes per fragment (default: 9)")


def _parse_positive_float(name: str, text: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise UserError(f"--{name} must be a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise UserError(f"--{name} must be positive, got {text}")
    return value


def _parse_float_list(name: str, text: str) -> tuple[float, ...]:
    """"0,-2,-4" -> (0.0, -2.0, -4.0); a UserError naming the flag otherwise."""
    import math

    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UserError(f"--{name} must be comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise UserError(f"--{name} must be comma-separated finite numbers, got {text!r}")
    return values


def _run_make_gt(args: argparse.Namespace) -> int:
    from pathlib import Path

    if not args.data:
        raise UserError("--data is required")
    workers = _parse_int("workers", args.workers, 1)
    fragment_size = _parse_int("fragment-size", args.fragment_size, 1)
    voxel_size_m = _parse_positive_float("voxel-size-m", args.voxel_size_m)
    data = Path(args.data)
    if not data.is_dir():
        raise UserError(f"--data {data} is not a folder")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")

    from eprecon.data.frames import DataError
    from eprecon.data.groundtruth import GroundTruthConfig, make_ground_truth

    # The shortest last fragment kept is 3 keyframes (the default), or the whole fragment
    # when fragments are shorter than that.
    config = GroundTruthConfig(voxel_size_m=voxel_size_m, fragment_size=fragment_size,
                               min_fragment_size=min(3, fragment_size))
    try:
        # No progress bar unless stderr is a terminal: logs and captured output stay clean.
        run = make_ground_truth(data, out=out, workers=workers,
                                progress=sys.stderr.isatty(), config=config)
    except DataError as err:
        raise UserError(str(err)) from None
    print(f"ground truth of {len(run.made) + len(run.skipped)} scenes ({len(run.made)} made, "
          f"{len(run.skipped)} already complete); splits in {run.splits_path}")
    return 0


def _configure_eval(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `_run_eval`, as for make-data: every bad argument is one line.
    parser.add_argument("--pred", nargs="+", default=None, metavar="DIR",
                        help="prediction folder(s) holding mesh.ply and instances.json, or "
                             "one folder of scene-named prediction folders (required)")
    parser.add_argument("--gt", nargs="+", default=None, metavar="SCENE_DIR",
                        help="ground-truth scene folder(s) in ScanNet's layout, as many as "
                             "--pred, or one folder of scenes to pair by name (required)")
    parser.add_argument("--out", default=None,
                        help="metrics file (default: PRED/metrics.json; required with "
                             "several --pred folders)")
    parser.add_argument("--export", default=None, metavar="DIR",
                        help="also write ScanNet benchmark submission files to DIR")
    parser.add_argument("--stride", default="1",
                        help="use every n-th ground-truth frame (default: 1, all)")
    parser.add_argument("--min-region-vertices", default="100",
                        help="smaller ground-truth instances and predicted masks are not "
                             "scored by AP (default: 100, the benchmark's)")
    parser.add_argument("--protocol", default="benchmark",
                        help="which ground-truth vertices the labels are scored on: "
                             "benchmark (all of them, the ScanNet benchmark's rules; "
                             "default) or seen (those some camera saw, for partial walks)")


def _run_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    if not args.pred:
        raise UserError("--pred is required")
    if not args.gt:
        raise UserError("--gt is required")
    stride = _parse_int("stride", args.stride, 1)
    min_region = _parse_int("min-region-vertices", args.min_region_vertices, 0)

    from eprecon.eval.evaluate import (
        PROTOCOLS,
        EvalConfig,
        EvalInputError,
        evaluate_many,
        find_gt_files,
        pair_folders,
        read_gt_mesh,
        write_metrics,
    )

    if args.protocol not in PROTOCOLS:
        raise UserError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got "
                        f"{args.protocol!r}")
    from eprecon.eval.raycast import RaycastUnavailable
    from eprecon.eval.report import format_class_table, format_table
    from eprecon.eval.scannet_export import (
        write_scannet_ground_truth,
        write_scannet_submission,
    )

    try:
        pairs = pair_folders(args.pred, args.gt)
    except EvalInputError as err:
        raise UserError(str(err)) from None
    if args.out:
        out = Path(args.out)
    elif len(args.pred) == 1:
        out = Path(args.pred[0]) / "metrics.json"
    else:
        raise UserError("--out is required with several --pred folders")
    if out.is_dir():
        raise UserError(f"--out {out} is a folder; give a file name")
    if not out.parent.is_dir():
        raise UserError(f"--out {out}: folder {out.parent} does not exist")
    export = Path(args.export) if args.export else None
    if export is not None and export.exists() and not export.is_dir():
        raise UserError(f"--export {export} exists and is not a folder")
    config = EvalConfig(frame_stride=stride, min_region_vertices=min_region,
                        protocol=args.protocol)
    try:
        evaluations, summary = evaluate_many(
            pairs, config, progress=lambda line: print(line, file=sys.stderr))
    except (EvalInputError, RaycastUnavailable) as err:
        raise UserError(str(err)) from None
    print(f"protocol: {PROTOCOLS[config.protocol]}")
    print(format_table([e.row for e in evaluations], summary))
    print()
    print(format_class_table(summary))
    write_metrics(out, evaluations, summary, config)
    print(f"wrote {out}")
    if export is not None:
        for ev in evaluations:
            write_scannet_submission(export, ev.name, ev.gt_labels, ev.gt_instances,
                                     ev.instance_info)
            truth = read_gt_mesh(find_gt_files(ev.row["gt"]))
            write_scannet_ground_truth(export, ev.name, truth.labels, truth.instances)
        print(f"wrote ScanNet benchmark files (predictions; ground truth in gt_semantic/, "
              f"gt_instance/) of {len(evaluations)} scene(s) to {export}")
    return 0


def _configure_train(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `_run_train`, as for make-data: every bad argument is one line.
    parser.add_argument("--data", default=None,
                        help="dataset folder with ground truth and splits.json (required)")
    parser.add_argument("--out", default=None,
                        help="run folder: checkpoints, logs, curves; a run there is resumed "
                             "(required)")
    parser.add_argument("--preset", default="cpu", help="model preset (default: cpu)")
    parser.add_argument("--stage", default="all",
                        help="depth_prior (stage 1), all (stage 2; default), "
                             "semantic_cue (the semantic cue's image head alone, the rest "
                             "of --init frozen), mono (the cue network alone, on single "
                             "views' depth and label images; the rest of --init kept), or "
                             "refiner (the scene refiner alone, on the scenes --init "
                             "reconstructs; the rest of --init kept)")
    parser.add_argument("--batch-size", default=None,
                        help="stage mono: views per step (default: 12); stage refiner: "
                             "voxels per step (default: 1024)")
    parser.add_argument("--init", default=None, metavar="CKPT",
                        help="start from these weights (stage 2: stage 1's "
                             "final.safetensors; the depth prior is then frozen)")
    parser.add_argument("--scenes-by", action="append", default=[], metavar="PREFIX=CKPT",
                        help="stage refiner: training scenes whose folder name starts with "
                             "PREFIX are reconstructed by CKPT instead of --init (e.g. an "
                             "earlier cue network that never saw them); repeatable")
    parser.add_argument("--fresh-refiner", action="store_true",
                        help="stage refiner: start the refiner from its initial values "
                             "even when --init has a trained one (needed when --init's "
                             "refiner is an ensemble, as the shipped weights' is)")
    parser.add_argument("--join-init-refiner", action="store_true",
                        help="stage refiner, with --fresh-refiner: the final weights' "
                             "refiner averages --init's (each of its members) and the one "
                             "trained here (an ensemble)")
    parser.add_argument("--segment-colour", default=None, metavar="P",
                        help="stage mono: the probability that a training view's regions "
                             "of one class each get their own random colour (default: 0)")
    parser.add_argument("--steps", default=None, help="optimizer steps")
    parser.add_argument("--epochs", default=None, help="epochs (with --steps: the first "
                                                       "reached ends the run)")
    parser.add_argument("--lr", default=None,
                        help="peak learning rate (default: 1e-3; stages mono and refiner "
                             "2e-3)")
    parser.add_argument("--threads", default=None, help="torch threads (default: torch's)")
    parser.add_argument("--time-budget-s", default=None,
                        help="stop cleanly with a checkpoint before this many seconds")
    parser.add_argument("--seed", default="0", help="seed (default: 0)")
    parser.add_argument("--warmup-steps", default="200",
                        help="linear learning-rate warm-up (default: 200)")
    parser.add_argument("--checkpoint-every", default="100",
                        help="steps between periodic checkpoints (default: 100)")
    parser.add_argument("--val-every", default="0",
                        help="steps between validations (default 0: at each epoch's end "
                             "and after the last step)")
    parser.add_argument("--val-max-fragments", default=None,
                        help="validate on at most this many fragments (default: all)")
    parser.add_argument("--no-depth-prior", action="store_true",
                        help="stage all: start reconstruction from every in-view coarse "
                             "voxel instead of the depth prior's selection")
    parser.add_argument("--val-scenes", default="2",
                        help="stage all: reconstruct this many whole validation scenes at "
                             "each validation and log their eval metrics (F-score, mIoU, "
                             "AP50, PQ) to val.csv; 0: losses only (default: 2)")
    parser.add_argument("--val-fine-thresholds", default="0",
                        help="stage all: comma-separated fine occupancy thresholds the "
                             "validation scenes are reconstructed at; the best F-score's "
                             "figures and threshold are logged, and best.safetensors keeps "
                             "that threshold (default: 0)")


def _run_train(args: argparse.Namespace) -> int:
    from pathlib import Path

    if not args.data:
        raise UserError("--data is required")
    if not args.out:
        raise UserError("--out is required")
    data, out = Path(args.data), Path(args.out)
    if not data.is_dir():
        raise UserError(f"--data {data} is not a folder")
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    if args.stage not in ("depth_prior", "all", "semantic_cue", "mono", "refiner"):
        raise UserError(f"--stage must be depth_prior, all, semantic_cue, mono or refiner, "
                        f"got {args.stage!r}")
    # A stage's own options given to another stage would be ignored without a word.
    for flag, given, stage in (("--scenes-by", bool(args.scenes_by), "refiner"),
                               ("--fresh-refiner", args.fresh_refiner, "refiner"),
                               ("--join-init-refiner", args.join_init_refiner, "refiner"),
                               ("--segment-colour", args.segment_colour is not None, "mono")):
        if given and args.stage != stage:
            raise UserError(f"{flag} is an option of --stage {stage}, not {args.stage}")
    steps = None if args.steps is None else _parse_int("steps", args.steps, 1)
    epochs = None if args.epochs is None else _parse_int("epochs", args.epochs, 1)
    if steps is None and epochs is None:
        raise UserError("give --steps or --epochs")
    common = {
        "data_dir": str(data), "out_dir": str(out),
        "lr": _parse_positive_float("lr", args.lr or ("2e-3" if args.stage in
                                                      ("mono", "refiner") else "1e-3")),
        "threads": None if args.threads is None else _parse_int("threads", args.threads, 1),
        "time_budget_s": (None if args.time_budget_s is None
                          else _parse_positive_float("time-budget-s", args.time_budget_s)),
        "seed": _parse_int("seed", args.seed, 0),
        "warmup_steps": _parse_int("warmup-steps", args.warmup_steps, 0),
    }
    ckpt_every = _parse_int("checkpoint-every", args.checkpoint_every, 1)
    val_every = _parse_int("val-every", args.val_every, 0)
    validation = {
        "max_fragments": (None if args.val_max_fragments is None
                          else _parse_int("val-max-fragments", args.val_max_fragments, 1)),
        "scenes": _parse_int("val-scenes", args.val_scenes, 0),
        "thresholds": _parse_float_list("val-fine-thresholds", args.val_fine_thresholds),
    }
    if args.init is not None and not Path(args.init).is_file():
        raise UserError(f"--init {args.init} is not a file")

    from eprecon.data.frames import DataError
    from eprecon.eval.evaluate import EvalInputError
    from eprecon.model.checkpoint import CheckpointError
    from eprecon.model.presets import PRESETS

    if args.preset not in PRESETS:
        raise UserError(f"unknown --preset {args.preset!r}; choose from {', '.join(PRESETS)}")
    if args.stage in ("mono", "refiner"):
        if epochs is not None or steps is None:
            what = "single views" if args.stage == "mono" else "voxels"
            raise UserError(f"stage {args.stage} counts --steps (batches of {what}), not "
                            f"--epochs")
        common.update(max_steps=steps, checkpoint_every=ckpt_every, val_every=val_every)
        job = (_train_mono_job if args.stage == "mono" else _train_refiner_job)(args, common)
    else:
        common.update(epochs=epochs, max_steps=steps, checkpoint_every_steps=ckpt_every,
                      val_every_steps=val_every)
        job = _train_fragments_job(args, common, **validation)

    def say(line: str) -> None:
        from tqdm import tqdm

        tqdm.write(line, file=sys.stderr)  # above a progress bar, if one is drawn

    try:
        result = job(say)
    except (DataError, CheckpointError, EvalInputError, ValueError) as err:
        raise UserError(str(err)) from None
    if result.rank != 0:
        print(f"rank {result.rank} of {result.world_size}: step {result.step} "
              f"({result.stopped}), weights sha256 {result.weights_sha256}")
        return 130 if result.stopped == "signal" else 0
    loss = result.last_losses.get("total", result.last_losses.get("loss"))
    print(f"stage {result.stage}: step {result.step} of {result.total_steps} "
          f"({result.stopped}; {result.steps_run} this run, {result.seconds:.0f} s"
          + (f", last loss {loss:.4g}" if loss is not None else "") + ")")
    print(f"checkpoint {result.checkpoint}"
          + (f"; final weights {result.final}" if result.final else "")
          + f"; weights sha256 {result.weights_sha256}")
    _record_run(out)
    return 130 if result.stopped == "signal" else 0


def _train_fragments_job(args: argparse.Namespace, common: dict, max_fragments: int | None,
                         scenes: int, thresholds: tuple[float, ...]) -> Callable:
    """Stages depth_prior, all and semantic_cue (`eprecon.train.fragments`)."""
    from eprecon.train.fragments import TrainConfig, train

    try:
        config = TrainConfig(preset=args.preset, stage=args.stage, init=args.init,
                             val_max_fragments=max_fragments,
                             use_depth_prior=False if args.no_depth_prior else None,
                             progress=sys.stderr.isatty(), **common)
    except ValueError as err:
        raise UserError(str(err)) from None
    hook = None
    if config.stage == "all" and scenes > 0:
        from eprecon.train.validate import scene_metrics

        hook = scene_metrics(scenes, thresholds)
    return lambda say: train(config, hook, say)


def _train_mono_job(args: argparse.Namespace, common: dict) -> Callable:
    """Stage mono: the cue network on single views (`eprecon.train.mono`)."""
    batch = _parse_int("batch-size", args.batch_size or "12", 1)
    recolour = 0.0
    if args.segment_colour is not None:
        try:
            recolour = float(args.segment_colour)
        except ValueError:
            recolour = -1.0
        if not 0 <= recolour <= 1:
            raise UserError(f"--segment-colour must be a probability in [0, 1], got "
                            f"{args.segment_colour!r}")
    from eprecon.train.mono import MonoTrainConfig, train_mono

    try:
        config = MonoTrainConfig(init=args.init, preset=args.preset, batch_size=batch,
                                 segment_colour=recolour, **common)
    except ValueError as err:
        raise UserError(str(err)) from None
    return lambda say: train_mono(config, say)


def _train_refiner_job(args: argparse.Namespace, common: dict) -> Callable:
    """Stage refiner: the scene refiner on reconstructed scenes (`eprecon.train.refiner`)."""
    if args.init is None:
        raise UserError("stage refiner needs --init (the network whose scenes it refines)")
    batch = _parse_int("batch-size", args.batch_size or "1024", 1)
    pairs = []
    for item in args.scenes_by:
        prefix, eq, path = item.partition("=")
        if not eq or not prefix or not path:
            raise UserError(f"--scenes-by {item!r}: expected PREFIX=CKPT")
        pairs.append((prefix, path))
    from eprecon.train.refiner import RefinerTrainConfig, train_refiner

    try:
        config = RefinerTrainConfig(init=args.init, scene_networks=tuple(pairs),
                                    batch_size=batch, fresh_refiner=args.fresh_refiner,
                                    join_init_refiner=args.join_init_refiner, **common)
    except ValueError as err:
        raise UserError(str(err)) from None
    return lambda say: train_refiner(config, say)


def _record_run(out: object) -> None:
    """`OUT/train.rrd`: the run's CSV logs as a Rerun recording (`pipeline.record.training`).
    The CSVs are what counts, so a recording that cannot be written is a warning, not a
    failed run."""
    from pipeline.record.training import write_training_recording

    try:
        path = write_training_recording(out)
    except Exception as err:  # rerun's errors vary; the run itself has succeeded
        print(f"eprecon train: warning: no Rerun recording of the logs ({type(err).__name__}: "
              f"{err})", file=sys.stderr)
        return
    if path is not None:
        print(f"logs as a Rerun recording: {path} (rerun {path})")


def _parse_tolerance(args: argparse.Namespace) -> object:
    import math

    from pipeline.replay import Tolerance

    values = []
    for name in ("atol", "rtol"):
        text = getattr(args, name)
        try:
            value = float(text)
        except ValueError:
            raise UserError(f"--{name} must be a number, got {text!r}") from None
        if not (math.isfinite(value) and value >= 0):
            raise UserError(f"--{name} must be >= 0, got {text}")
        values.append(value)
    return Tolerance(*values)


def _add_tolerance(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--atol", default="0", metavar="X",
                        help="absolute tolerance on float tensors (default: 0, bit-identical; "
                             "integer tensors must always be equal)")
    parser.add_argument("--rtol", default="0", metavar="X",
                        help="tolerance relative to the recorded tensor's largest magnitude "
                             "(default: 0)")


def _configure_replay(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", nargs="?", default=None, metavar="REC.mcap",
                        help="an MCAP recording of ours (e.g. DIR/recording.mcap of a run)")
    parser.add_argument("--stages", default=None, metavar="NAMES",
                        help="comma-separated stages to re-run (default: every recorded one "
                             "of pose, keyframes, depth_prior, recon, panoptic, fusion)")
    parser.add_argument("--checkpoint", default=None, metavar="F",
                        help="weights (default: the run's, from summary.json beside the "
                             "recording, else the shipped weights)")
    _add_tolerance(parser)
    parser.add_argument("--threads", default=None, metavar="N",
                        help="torch threads (default: the run's, from summary.json; outputs "
                             "are bit-identical only at the same count)")
    parser.add_argument("--report", default=None, metavar="F",
                        help="JSON report (default: replay.json beside the recording)")
    parser.add_argument("--regenerate-golden", nargs="?", const="", default=None,
                        metavar="DIR",
                        help="instead of replaying: remake the golden recording and its tiny "
                             "checkpoint (default DIR: recordings/golden of this checkout)")


def _run_replay(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pipeline.replay import ReplayConfig, ReplayError, make_golden, parse_stages, replay

    if args.regenerate_golden is not None:
        if args.recording:
            raise UserError("give either REC.mcap or --regenerate-golden, not both")
        try:
            made = make_golden(args.regenerate_golden or None)
        except ReplayError as err:
            raise UserError(str(err)) from None
        for path, size, before, after in made.files.values():
            change = "new" if before is None else ("unchanged" if before == after
                                                   else "changed")
            print(f"{path}: {size / 1e6:.2f} MB, content {after[:16]} ({change})")
        s = made.summary
        print(f"golden: {s['frames']} frames, {s['keyframes']} keyframes, {s['fragments']} "
              f"fragments, mesh {s['mesh']['faces']} faces, {s['instances']} instances")
        return 0
    if not args.recording:
        raise UserError("REC.mcap is required (or --regenerate-golden)")
    tolerance = _parse_tolerance(args)
    threads = None if args.threads is None else _parse_int("threads", args.threads, 1)
    recording = Path(args.recording)
    report_path = Path(args.report) if args.report else recording.parent / "replay.json"
    if report_path.is_dir():
        raise UserError(f"--report {report_path} is a folder; give a file name")
    try:
        stages = parse_stages(args.stages)
        report = replay(ReplayConfig(recording, stages=stages, checkpoint=args.checkpoint,
                                     tolerance=tolerance, threads=threads))
    except ReplayError as err:
        raise UserError(str(err)) from None
    print(report.table())
    for note in report.notes:
        print(f"note: {note}")
    try:
        report.write(report_path)
    except OSError as err:
        raise UserError(f"--report {report_path}: cannot write it ({err.strerror or err})"
                        ) from None
    print(report.verdict())
    print(f"report: {report_path}")
    return 0 if report.passed else 1


def _configure_diff(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", nargs="?", default=None, metavar="A",
                        help="a recording: .mcap (ours) or .rrd")
    parser.add_argument("b", nargs="?", default=None, metavar="B",
                        help="the other recording, of the same kind")
    _add_tolerance(parser)
    parser.add_argument("--report", default=None, metavar="F",
                        help="also write the comparison as JSON (MCAP recordings)")


def _run_diff(args: argparse.Namespace) -> int:
    from pathlib import Path

    if not args.a or not args.b:
        raise UserError("give two recordings: A B (.mcap or .rrd)")
    a, b = Path(args.a), Path(args.b)
    kinds = {p.suffix.lower() for p in (a, b)}
    if len(kinds) != 1 or kinds - {".mcap", ".rrd"}:
        raise UserError(f"{a} and {b}: give two .mcap or two .rrd recordings")
    tolerance = _parse_tolerance(args)

    from pipeline.replay import ReplayError, diff_recordings, diff_rrd

    try:
        if kinds == {".rrd"}:
            result = diff_rrd(a, b)
            print(f"{a} vs {b}: {result.message}")
            return 0 if result.equal else 1
        report = diff_recordings(a, b, tolerance)
    except ReplayError as err:
        raise UserError(str(err)) from None
    print(report.table())
    for note in report.notes:
        print(f"note: {note}")
    if args.report:
        try:
            report.write(args.report)
        except OSError as err:
            raise UserError(f"--report {args.report}: cannot write it "
                            f"({err.strerror or err})") from None
    print(report.verdict())
    return 0 if report.passed else 1


def _configure_profile(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", nargs="?", default=None, metavar="DIR|REC.mcap",
                        help="a run's output folder (timings from its recording.rrd) or a "
                             "recording (timings from the .rrd beside it, else measured by "
                             "replaying it)")
    parser.add_argument("--out", default=None, metavar="DIR2",
                        help="where profile.json and profile.png go (default: the input's "
                             "folder)")
    parser.add_argument("--checkpoint", default=None, metavar="F",
                        help="weights, when the timings are measured by replay (default: the "
                             "run's, else the shipped ones)")
    parser.add_argument("--threads", default=None, metavar="N",
                        help="torch threads, when measured by replay (default: the run's)")


def _run_profile(args: argparse.Namespace) -> int:
    from pathlib import Path

    if not args.input:
        raise UserError("DIR or REC.mcap is required")
    threads = None if args.threads is None else _parse_int("threads", args.threads, 1)

    from pipeline.profile import profile
    from pipeline.replay import ReplayError

    try:
        result = profile(Path(args.input), out_dir=args.out, checkpoint=args.checkpoint,
                         threads=threads)
    except ReplayError as err:
        raise UserError(str(err)) from None
    print(result.table())
    print("wrote " + ", ".join(str(p) for p in result.files.values()))
    return 0


def _configure_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", nargs="?", default=None, metavar="show",
                        help="show: print a network's configuration as JSON (sorted keys, "
                             "every default that depends on other fields spelled out)")
    parser.add_argument("--preset", default=None, metavar="P",
                        help="a model preset (paper, cpu, tiny)")
    parser.add_argument("--checkpoint", default=None, metavar="F",
                        help="a checkpoint's configuration, migrated to the current schema "
                             "(default, without --preset: the shipped "
                             "weights/eprecon_cpu.safetensors)")


def _run_config(args: argparse.Namespace) -> int:
    if args.action != "show":
        raise UserError("ACTION is required: show" if args.action is None
                        else f"unknown action {args.action!r}; the one action is show")
    if args.preset is not None and args.checkpoint is not None:
        raise UserError("give --preset or --checkpoint, not both")

    from eprecon.model.checkpoint import CheckpointError, read_checkpoint
    from eprecon.model.presets import PRESETS

    if args.preset is not None:
        if args.preset not in PRESETS:
            raise UserError(f"unknown --preset {args.preset!r}; choose from "
                            f"{', '.join(PRESETS)}")
        config = PRESETS[args.preset]
    else:
        from pipeline.run import shipped_checkpoint

        path = args.checkpoint if args.checkpoint is not None else shipped_checkpoint()
        try:
            config = read_checkpoint(path).config
        except CheckpointError as err:
            raise UserError(str(err)) from None
    print(config.resolved().to_json())
    return 0


_SUBCOMMANDS: tuple[Subcommand, ...] = (
    Subcommand("demo", "run the whole pipeline on a generated room and score it",
               _configure_demo, _run_demo),
    Subcommand("run", "reconstruct a video, dataset folder or recording into a labelled mesh",
               _configure_run, _run_run),
    Subcommand("info", "print versions, threads and devices", _configure_info, _run_info),
    Subcommand("config", "print a network's resolved configuration (a preset's or a "
               "checkpoint's) as JSON", _configure_config, _run_config),
    Subcommand("make-data", "generate synthetic scenes in ScanNet's layout",
               _configure_make_data, _run_make_data),
    Subcommand("make-gt", "make training ground truth (TSDF, labels, fragments) per scene",
               _configure_make_gt, _run_make_gt),
    Subcommand("eval", "score predictions against ground truth (Acc/Comp/F, mIoU, AP, PQ)",
               _configure_eval, _run_eval),
    Subcommand("train", "train the network (stage depth_prior, then all), resumable",
               _configure_train, _run_train),
    Subcommand("replay", "re-run each recorded stage on its recorded inputs and compare",
               _configure_replay, _run_replay),
    Subcommand("diff", "compare two recordings (.mcap stage by stage, or .rrd without timings)",
               _configure_diff, _run_diff),
    Subcommand("profile", "per-stage latency per fragment, queue waits, memory; table and plot",
               _configure_profile, _run_profile),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="eprecon",
        description="Real-time panoptic 3D reconstruction from monocular video (EPRecon).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for cmd in _SUBCOMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args._run(args))
    except UserError as err:
        print(f"eprecon {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"eprecon {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
