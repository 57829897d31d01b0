"""`eprecon demo` and `eprecon run`: the pipeline on a generated room, or on the user's
input (`pipeline.demo`, `pipeline.run`).

`pipeline.demo` and `pipeline.run` (numpy, torch, the model) are imported inside the
run functions: `eprecon --help` imports this module.
"""

from __future__ import annotations

import argparse
import os
import sys

from pipeline.cli.args import UserError, parse_int, parse_positive_float


def configure_demo(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    parser.add_argument("--checkpoint", default=None, metavar="F",
                        help="weights (default: the shipped weights/eprecon_cpu.safetensors)")


def run_demo(args: argparse.Namespace) -> int:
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


def configure_run(parser: argparse.ArgumentParser) -> None:
    # Values are parsed in `run_run`: every bad argument is one line (`pipeline.cli.args`).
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
    parser.add_argument("--verbose", action="store_true",
                        help="structure from motion: show pycolmap's own log lines")
    parser.add_argument("--sync", action="store_true",
                        help="run the stages in order in one thread (debugging)")
    parser.add_argument("--threads", default=None, metavar="N", help="torch threads")
    parser.add_argument("--no-rrd", action="store_true", help="do not write recording.rrd")
    parser.add_argument("--no-mcap", action="store_true", help="do not write recording.mcap")
    parser.add_argument("--record", default="review", metavar="LEVEL",
                        help="what the recording holds: full (every stage's exact tensors, "
                             "what replay and diff read; ~2.2 MB a 640x480 frame), review "
                             "(what a person looks at in Rerun / Foxglove, the tensors as "
                             "hashes), off (no recording; default: review)")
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
                             "once (default: one at a time; the fusion runs beside them)")
    parser.add_argument("--max-image-side", default="1280", metavar="PX",
                        help="frames with a longer side above PX pixels (a 4K video) are "
                             "resized to it as read (default: 1280; 0: frames as read)")
    parser.add_argument("--max-recording-gb", default=None, metavar="G",
                        help="keep the recording (recording.mcap and .rrd) within G GB: "
                             "from 80 %% of it only what a person reviews is written (replay "
                             "covers the run up to there), at G it stops; summary.json says "
                             "where (default: no limit)")
    parser.add_argument("--rrd-part-fragments", default=None, metavar="N",
                        help="write the .rrd in parts of N fragments (recording.rrd, "
                             "recording.part1.rrd, ...: one recording in the viewer; a "
                             "part's end gives back the memory Rerun keeps per chunk "
                             "written); 0: one file (default: 100)")
    parser.add_argument("--torch-profile", action="store_true",
                        help="also write DIR/trace.json, a Chrome trace (torch.profiler) of "
                             "one fragment through the model stages")


def run_run(args: argparse.Namespace) -> int:
    if not args.input:
        raise UserError("INPUT is required (a video file, a dataset folder or a recording)")
    if not args.out:
        raise UserError("--out is required")
    camera_height = parse_positive_float("camera-height", args.camera_height)
    scale = None if args.scale is None else parse_positive_float("scale", args.scale)
    threads = None if args.threads is None else parse_int("threads", args.threads, 1)
    max_gb = (None if args.max_recording_gb is None
              else parse_positive_float("max-recording-gb", args.max_recording_gb))
    max_side = parse_int("max-image-side", args.max_image_side, 0)
    part_fragments = (None if args.rrd_part_fragments is None
                      else parse_int("rrd-part-fragments", args.rrd_part_fragments, 0))
    if args.record not in ("full", "review", "off"):
        raise UserError(f"--record must be full, review or off, got {args.record!r}")
    record_on = args.record != "off"
    if 0 < max_side < 16:
        raise UserError("--max-image-side must be 0 (off) or at least 16 pixels")

    from pipeline.run import RunConfig, RunError, run

    # FFmpeg prints its own complaints about a broken video ("moov atom not found") on
    # stderr, beside our one-line error; the reader reports skipped frames itself.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    config = RunConfig(input=args.input, out_dir=args.out, poses=args.poses,
                       intrinsics=args.intrinsics, checkpoint=args.checkpoint,
                       camera_height_m=camera_height, scale=scale, sync=args.sync,
                       sfm_log=args.verbose,
                       threads=threads, rrd=record_on and not args.no_rrd,
                       mcap=record_on and not args.no_mcap,
                       record="full" if args.record == "off" else args.record,
                       bf16=args.bf16, torch_profile=args.torch_profile,
                       overlap_model=args.overlap_model, sensor_depth=args.sensor_depth,
                       mvs=not args.no_mvs, cue_tta=not args.no_cue_tta,
                       check_focal=not args.keep_intrinsics,
                       max_image_side_px=max_side or None, max_recording_gb=max_gb,
                       rrd_part_fragments=part_fragments)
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
          f"keyframes/s, peak {s['peak_rss_mb']:.0f} MB); poses: {s['pose_source']}; "
          f"intrinsics: {s['intrinsics']['from']}")
    print(f"wrote {result.out_dir}/: " + ", ".join(sorted(result.files)))
    if "recording.rrd" in result.files:
        rrd = [str(result.files[n]) for n in result.summary.get("rrd_parts", ["recording.rrd"])]
        # The parts of a long run are one recording to the viewer (the same recording id).
        print("open the recording: rerun " + " ".join(rrd))
    return 130 if result.interrupted else 0
