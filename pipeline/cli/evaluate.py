"""`eprecon eval`: predictions scored against ground truth (`eprecon.eval`).

`eprecon.eval` (torch, numpy) is imported inside `run_eval`: `eprecon --help` imports
this module.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.cli.args import UserError, parse_int


def configure_eval(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `run_eval`: every bad argument is one line (`pipeline.cli.args`).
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


def run_eval(args: argparse.Namespace) -> int:
    if not args.pred:
        raise UserError("--pred is required")
    if not args.gt:
        raise UserError("--gt is required")
    stride = parse_int("stride", args.stride, 1)
    min_region = parse_int("min-region-vertices", args.min_region_vertices, 0)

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
