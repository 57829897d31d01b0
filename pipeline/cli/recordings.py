"""`eprecon replay`, `eprecon diff` and `eprecon profile`: what a recording holds, re-run,
compared and timed (`pipeline.replay`, `pipeline.profile`).

`pipeline.replay` and `pipeline.profile` (torch, mcap, rerun, cv2) are imported inside
the run functions: `eprecon --help` imports this module.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from pipeline.cli.args import UserError, parse_int


def _parse_tolerance(args: argparse.Namespace) -> object:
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


def configure_replay(parser: argparse.ArgumentParser) -> None:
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


def run_replay(args: argparse.Namespace) -> int:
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
    threads = None if args.threads is None else parse_int("threads", args.threads, 1)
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


def configure_diff(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", nargs="?", default=None, metavar="A",
                        help="a recording: .mcap (ours) or .rrd")
    parser.add_argument("b", nargs="?", default=None, metavar="B",
                        help="the other recording, of the same kind")
    _add_tolerance(parser)
    parser.add_argument("--report", default=None, metavar="F",
                        help="also write the comparison as JSON (MCAP recordings)")


def run_diff(args: argparse.Namespace) -> int:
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


def configure_profile(parser: argparse.ArgumentParser) -> None:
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


def run_profile(args: argparse.Namespace) -> int:
    if not args.input:
        raise UserError("DIR or REC.mcap is required")
    threads = None if args.threads is None else parse_int("threads", args.threads, 1)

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
