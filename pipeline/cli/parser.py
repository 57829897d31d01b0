"""The `eprecon` parser: one subcommand per user job, and `main`, which runs one.

Subcommands are registered in `SUBCOMMANDS`; each has a `configure(parser)` that adds its
arguments and a `run(args) -> int` that returns the exit code, in the module of its group.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pipeline.cli import data, evaluate, info, reconstruct, recordings, train
from pipeline.cli.args import UserError


@dataclass(frozen=True)
class Subcommand:
    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


SUBCOMMANDS: tuple[Subcommand, ...] = (
    Subcommand("demo", "run the whole pipeline on a generated room and score it",
               reconstruct.configure_demo, reconstruct.run_demo),
    Subcommand("run", "reconstruct a video, dataset folder or recording into a labelled mesh",
               reconstruct.configure_run, reconstruct.run_run),
    Subcommand("info", "print versions, threads and devices", info.configure_info,
               info.run_info),
    Subcommand("config", "print a network's resolved configuration (a preset's or a "
               "checkpoint's) as JSON", info.configure_config, info.run_config),
    Subcommand("make-data", "generate synthetic scenes in ScanNet's layout",
               data.configure_make_data, data.run_make_data),
    Subcommand("make-gt", "make training ground truth (TSDF, labels, fragments) per scene",
               data.configure_make_gt, data.run_make_gt),
    Subcommand("eval", "score predictions against ground truth (Acc/Comp/F, mIoU, AP, PQ)",
               evaluate.configure_eval, evaluate.run_eval),
    Subcommand("train", "train the network (stage depth_prior, then all), resumable",
               train.configure_train, train.run_train),
    Subcommand("replay", "re-run each recorded stage on its recorded inputs and compare",
               recordings.configure_replay, recordings.run_replay),
    Subcommand("diff", "compare two recordings (.mcap stage by stage, or .rrd without timings)",
               recordings.configure_diff, recordings.run_diff),
    Subcommand("profile", "per-stage latency per fragment, queue waits, memory; table and plot",
               recordings.configure_profile, recordings.run_profile),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="eprecon",
        description="Real-time panoptic 3D reconstruction from monocular video (EPRecon).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for cmd in SUBCOMMANDS:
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
