"""`eprecon train`: every training stage, resumable (`eprecon.train`); also run by
`torchrun -m pipeline.cli train ...` on several processes.

`eprecon.train` (torch, the model) and tqdm are imported inside the run functions:
`eprecon --help` imports this module.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path

from pipeline.cli.args import UserError, parse_float_list, parse_int, parse_positive_float


def configure_train(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `run_train`: every bad argument is one line (`pipeline.cli.args`).
    parser.add_argument("--data", default=None,
                        help="dataset folder with ground truth and splits.json (required)")
    parser.add_argument("--out", default=None,
                        help="run folder: checkpoints, logs, curves; a run there is resumed "
                             "(required)")
    parser.add_argument("--preset", default="cpu", help="model preset (default: cpu)")
    parser.add_argument("--stage", default="all",
                        help="depth_prior (stage 1), all (stage 2; default), "
                             "semantic_cue (the semantic cue's image head alone, the rest "
                             "of --init frozen), queries (the panoptic head's mask-"
                             "transformer queries alone, the rest of --init frozen), "
                             "panoptic (the whole panoptic head alone, likewise), mono "
                             "(the cue network alone, on single "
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
    parser.add_argument("--distill", action="store_true",
                        help="stage refiner: the refiner learns --init's refiner's class "
                             "distribution on every voxel (not the ground truth), to replace "
                             "it at a fraction of its cost")
    parser.add_argument("--refiner-hidden", default=None, metavar="H",
                        help="stage refiner: hidden width of the refiner trained (default: "
                             "--init's)")
    parser.add_argument("--mono-encoder", default=None, metavar="E",
                        help="stage mono: a new cue network with this encoder (mnasnet or "
                             "efficientnet_lite0, ImageNet-pretrained) replaces --init's, "
                             "whose other weights are kept")
    parser.add_argument("--segment-colour", default=None, metavar="P",
                        help="stage mono: the probability that a training view's regions "
                             "of one class each get their own random colour (default: 0)")
    parser.add_argument("--sweep-depth", default=None, metavar="DEG,M",
                        help="fragment stages: give the network measured depth as `eprecon "
                             "run` does, each keyframe's plane-sweep depth, on poses "
                             "disturbed per frame by DEG degrees and M metres (e.g. "
                             "0.1,0.003; 0,0 for the true poses)")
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
    parser.add_argument("--features-from", default=None, metavar="F",
                        help="fragment stages: what the panoptic head reads, both, voxels "
                             "or images (the paper's Table V rows; default: the model's)")
    parser.add_argument("--no-depth-prior", action="store_true",
                        help="stage all: start reconstruction from every in-view coarse "
                             "voxel instead of the depth prior's selection")
    parser.add_argument("--depth-prior", action="store_true",
                        help="stage all: start reconstruction from the depth prior's "
                             "selection even where --init's model does not")
    parser.add_argument("--val-scenes", default="2",
                        help="stage all: reconstruct this many whole validation scenes at "
                             "each validation and log their eval metrics (F-score, mIoU, "
                             "AP50, PQ) to val.csv; 0: losses only (default: 2)")
    parser.add_argument("--val-fine-thresholds", default="0",
                        help="stage all: comma-separated fine occupancy thresholds the "
                             "validation scenes are reconstructed at; the best F-score's "
                             "figures and threshold are logged, and best.safetensors keeps "
                             "that threshold (default: 0)")


def run_train(args: argparse.Namespace) -> int:
    if not args.data:
        raise UserError("--data is required")
    if not args.out:
        raise UserError("--out is required")
    data, out = Path(args.data), Path(args.out)
    if not data.is_dir():
        raise UserError(f"--data {data} is not a folder")
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    if args.stage not in ("depth_prior", "all", "semantic_cue", "queries", "panoptic", "mono",
                          "refiner"):
        raise UserError(f"--stage must be depth_prior, all, semantic_cue, queries, panoptic, "
                        f"mono or refiner, got {args.stage!r}")
    if args.features_from not in (None, "both", "voxels", "images"):
        raise UserError(f"--features-from must be both, voxels or images, got "
                        f"{args.features_from!r}")
    if args.features_from is not None and args.stage in ("mono", "refiner"):
        raise UserError(f"--features-from is an option of the fragment stages, not "
                        f"{args.stage}")
    # A stage's own options given to another stage would be ignored without a word.
    for flag, given, stage in (("--scenes-by", bool(args.scenes_by), "refiner"),
                               ("--fresh-refiner", args.fresh_refiner, "refiner"),
                               ("--join-init-refiner", args.join_init_refiner, "refiner"),
                               ("--distill", args.distill, "refiner"),
                               ("--refiner-hidden", args.refiner_hidden is not None,
                                "refiner"),
                               ("--segment-colour", args.segment_colour is not None, "mono"),
                               ("--mono-encoder", args.mono_encoder is not None, "mono"),
                               ("--sweep-depth", args.sweep_depth is not None, "all"),
                               ("--depth-prior", args.depth_prior, "all")):
        if given and args.stage != stage:
            raise UserError(f"{flag} is an option of --stage {stage}, not {args.stage}")
    if args.depth_prior and args.no_depth_prior:
        raise UserError("give --depth-prior or --no-depth-prior, not both")
    steps = None if args.steps is None else parse_int("steps", args.steps, 1)
    epochs = None if args.epochs is None else parse_int("epochs", args.epochs, 1)
    if steps is None and epochs is None:
        raise UserError("give --steps or --epochs")
    common = {
        "data_dir": str(data), "out_dir": str(out),
        "lr": parse_positive_float("lr", args.lr or ("2e-3" if args.stage in
                                                      ("mono", "refiner") else "1e-3")),
        "threads": None if args.threads is None else parse_int("threads", args.threads, 1),
        "time_budget_s": (None if args.time_budget_s is None
                          else parse_positive_float("time-budget-s", args.time_budget_s)),
        "seed": parse_int("seed", args.seed, 0),
        "warmup_steps": parse_int("warmup-steps", args.warmup_steps, 0),
    }
    ckpt_every = parse_int("checkpoint-every", args.checkpoint_every, 1)
    val_every = parse_int("val-every", args.val_every, 0)
    validation = {
        "max_fragments": (None if args.val_max_fragments is None
                          else parse_int("val-max-fragments", args.val_max_fragments, 1)),
        "scenes": parse_int("val-scenes", args.val_scenes, 0),
        "thresholds": parse_float_list("val-fine-thresholds", args.val_fine_thresholds),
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
    """Stages depth_prior, all, semantic_cue, queries and panoptic
    (`eprecon.train.fragments`)."""
    from eprecon.train.fragments import TrainConfig, train

    try:
        config = TrainConfig(preset=args.preset, stage=args.stage, init=args.init,
                             val_max_fragments=max_fragments,
                             sweep_input=_sweep_input(args.sweep_depth),
                             use_depth_prior=(False if args.no_depth_prior else
                                              True if args.depth_prior else None),
                             features_from=args.features_from,
                             progress=sys.stderr.isatty(), **common)
    except ValueError as err:
        raise UserError(str(err)) from None
    hook = None
    if config.stage == "all" and scenes > 0:
        from eprecon.train.validate import scene_metrics

        hook = scene_metrics(scenes, thresholds)
    return lambda say: train(config, hook, say)


def _sweep_input(spec: str | None) -> object:
    """`--sweep-depth DEG,M` as a `SweepInput` (None without the option)."""
    if spec is None:
        return None
    from eprecon.train.sweep_input import SweepInput

    parts = spec.split(",")
    try:
        deg, m = (float(v) for v in parts)
        return SweepInput(pose_noise_deg=deg, pose_noise_m=m)
    except ValueError:
        raise UserError(f"--sweep-depth expects DEG,M (two numbers >= 0), got {spec!r}"
                        ) from None


def _train_mono_job(args: argparse.Namespace, common: dict) -> Callable:
    """Stage mono: the cue network on single views (`eprecon.train.mono`)."""
    batch = parse_int("batch-size", args.batch_size or "12", 1)
    recolour = 0.0
    if args.segment_colour is not None:
        try:
            recolour = float(args.segment_colour)
        except ValueError:
            recolour = -1.0
        if not 0 <= recolour <= 1:
            raise UserError(f"--segment-colour must be a probability in [0, 1], got "
                            f"{args.segment_colour!r}")
    from eprecon.model.checkpoint import CheckpointError, read_checkpoint
    from eprecon.model.mono import MonoConfig
    from eprecon.model.presets import get_preset
    from eprecon.train.mono import MonoTrainConfig, train_mono

    try:
        mono = None
        if args.mono_encoder is not None:
            # The new cue network keeps what the network it joins expects of its cue
            # network (heads, image size); only the encoder changes.
            try:
                start = (read_checkpoint(args.init).config if args.init is not None
                         else get_preset(args.preset))
            except CheckpointError as err:
                raise UserError(str(err)) from None
            mono = dataclasses.replace(start.mono or MonoConfig(), encoder=args.mono_encoder)
        config = MonoTrainConfig(init=args.init, preset=args.preset, batch_size=batch,
                                 segment_colour=recolour, mono=mono,
                                 fresh_mono=mono is not None, **common)
    except ValueError as err:
        raise UserError(f"--mono-encoder: {err}" if "encoder" in str(err) else str(err)
                        ) from None
    return lambda say: train_mono(config, say)


def _train_refiner_job(args: argparse.Namespace, common: dict) -> Callable:
    """Stage refiner: the scene refiner on reconstructed scenes (`eprecon.train.refiner`)."""
    if args.init is None:
        raise UserError("stage refiner needs --init (the network whose scenes it refines)")
    batch = parse_int("batch-size", args.batch_size or "1024", 1)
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
                                    join_init_refiner=args.join_init_refiner,
                                    distill=args.distill,
                                    refiner_hidden=None if args.refiner_hidden is None else
                                    parse_int("refiner-hidden", args.refiner_hidden, 1),
                                    **common)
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
