"""`eprecon make-data` and `eprecon make-gt`: synthetic scenes, and the training ground
truth of a dataset's scenes (`eprecon.data.synthetic`, `eprecon.data.groundtruth`).

`eprecon.data` (torch, numpy, cv2) is imported inside the run functions:
`eprecon --help` imports this module.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.cli.args import UserError, parse_int, parse_positive_float


def configure_make_data(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `run_make_data`: every bad argument is one line
    # (`pipeline.cli.args`).
    parser.add_argument("--out", default=None, help="output folder (required)")
    parser.add_argument("--scenes", default=None, help="number of scenes (required)")
    parser.add_argument("--frames", default=None,
                        help="frames per scene (default: the preset's)")
    parser.add_argument("--seed", default="0", help="dataset seed (default: 0)")
    parser.add_argument("--preset", default="default",
                        help="tiny, default, train or train_photo (default: default)")
    parser.add_argument("--workers", default="1", help="parallel processes (default: 1)")


def run_make_data(args: argparse.Namespace) -> int:
    if not args.out:
        raise UserError("--out is required")
    scenes = parse_int("scenes", args.scenes, 1)
    frames = None if args.frames is None else parse_int("frames", args.frames, 1)
    seed = parse_int("seed", args.seed, 0)
    workers = parse_int("workers", args.workers, 1)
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


def configure_make_gt(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `run_make_gt`: every bad argument is one line (`pipeline.cli.args`).
    parser.add_argument("--data", default=None,
                        help="dataset folder holding scene folders (required)")
    parser.add_argument("--out", default=None,
                        help="write OUT/SCENE/ (and OUT/splits.json) instead of SCENE/gt/")
    parser.add_argument("--workers", default="1", help="parallel processes (default: 1)")
    parser.add_argument("--voxel-size-m", default="0.04",
                        help="finest voxel, metres; levels are 4x, 2x, 1x (default: 0.04)")
    parser.add_argument("--fragment-size", default="9",
                        help="keyframes per fragment (default: 9)")


def run_make_gt(args: argparse.Namespace) -> int:
    if not args.data:
        raise UserError("--data is required")
    workers = parse_int("workers", args.workers, 1)
    fragment_size = parse_int("fragment-size", args.fragment_size, 1)
    voxel_size_m = parse_positive_float("voxel-size-m", args.voxel_size_m)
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
