"""End-to-end throughput of `eprecon run`: keyframes per second, per-stage latency, memory.

    .venv/bin/python benchmarks/pipeline_throughput.py                  # 300-frame video
    .venv/bin/python benchmarks/pipeline_throughput.py --frames 30 --checkpoint CKPT

Generates (once, into --work) a room walk in ScanNet's layout with its video, or takes
--scene, and runs `eprecon run VIDEO --poses SCENE/pose --intrinsics ...` in a fresh
process, threaded (decode and pose overlap the model), with the shipped weights or
--checkpoint. Prints keyframes/s, the per-stage p50 / p95 / max process times and the
run's peak RSS, from the run's summary.json. The issue's target on this machine (2 cores):
>= 6 keyframes/s and <= 4 GB for a 10 m x 10 m room.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

TARGET_KEYFRAMES_PER_S = 6.0
TARGET_PEAK_MB = 4096.0


def make_scene(work: Path, frames: int, size: tuple[int, int], seed: int,
               room_m: float | None = None) -> Path:
    """A generated room (default preset at `size`; `room_m`: a square room of that side),
    reused when already there."""
    from eprecon.data.synthetic import generate_scene, get_preset

    tag = f"_room{room_m:g}m" if room_m else ""
    root = work / f"data_{frames}f_{size[0]}x{size[1]}_s{seed}{tag}"
    scene = root / "scene0000_00"
    if (scene / "scene.json").is_file():
        return scene
    preset = dataclasses.replace(get_preset("default"), width=size[0], height=size[1])
    if room_m:
        preset = dataclasses.replace(preset, layout=dataclasses.replace(
            preset.layout, side_m=(room_m, room_m), l_shape_prob=0.0))
    t0 = time.perf_counter()
    scene = generate_scene(root, 0, frames=frames, seed=seed, preset=preset)
    print(f"generated {scene} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return scene


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=None,
                        help="a scene folder with video.mp4, pose/ and intrinsic/ (default: "
                             "generate one)")
    parser.add_argument("--frames", type=int, default=300, help="generated walk length")
    parser.add_argument("--size", default="640x480", help="generated image size WxH")
    parser.add_argument("--seed", type=int, default=0, help="generator seed")
    parser.add_argument("--room-m", type=float, default=10.0,
                        help="side of the generated square room, metres (default 10: the "
                             "memory target's room)")
    parser.add_argument("--generate-only", action="store_true",
                        help="make the scene and stop")
    parser.add_argument("--work", type=Path, default=Path("/tmp/eprecon_bench"),
                        help="where the scene and the run's outputs go")
    parser.add_argument("--checkpoint", default=None, help="weights (default: the shipped)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--no-record", action="store_true",
                        help="run without the .rrd and .mcap recordings")
    parser.add_argument("--sync", action="store_true", help="all stages in one thread")
    parser.add_argument("--overlap-model", action="store_true",
                        help="let the model stages compute at once (eprecon run's option)")
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    args = parser.parse_args(argv)

    w, h = (int(v) for v in args.size.lower().split("x"))
    args.work.mkdir(parents=True, exist_ok=True)
    scene = args.scene or make_scene(args.work, args.frames, (w, h), args.seed, args.room_m)
    if args.generate_only:
        print(scene)
        return 0
    out = args.work / "out"
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(scene / "video.mp4"),
           "--poses", str(scene / "pose"),
           "--intrinsics", str(scene / "intrinsic" / "intrinsic_color.txt"),
           "--out", str(out)]
    if args.checkpoint:
        cmd += ["--checkpoint", str(args.checkpoint)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if args.no_record:
        cmd += ["--no-rrd", "--no-mcap"]
    if args.sync:
        cmd.append("--sync")
    if args.overlap_model:
        cmd.append("--overlap-model")
    if args.bf16:
        cmd.append("--bf16")
    print("$ " + " ".join(cmd), file=sys.stderr)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=Path(__file__).resolve().parent.parent)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        print(f"eprecon run failed with exit code {proc.returncode}", file=sys.stderr)
        return proc.returncode
    s = json.loads((out / "summary.json").read_text())

    print()
    print(f"input: {s['frames']} frames of {scene / 'video.mp4'}, given poses; "
          f"{s['keyframes']} keyframes, {s['fragments']} fragments; model {s['model']}, "
          f"{s['mode']} (model stages {s.get('model_stages', '?')}), {s['threads']} torch "
          f"threads, bf16 {s.get('bf16')}, recording "
          f"{'off' if args.no_record else 'on'}")
    print(f"end to end: {s['wall_s']:.1f} s ({elapsed:.1f} s with process start), "
          f"{s['keyframes_per_s']:.2f} keyframes/s (target >= {TARGET_KEYFRAMES_PER_S:g}), "
          f"peak RSS {s['peak_rss_mb']:.0f} MB (target <= {TARGET_PEAK_MB:.0f})")
    print(f"scene: {s['scene_voxels']} voxels, mesh {s['mesh']['vertices']} vertices, "
          f"{s['instances']} instances")
    print()
    print(f"{'stage':<12}{'calls':>7}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}"
          f"{'total s':>9}{'wait ms':>9}")
    for name, t in s["stages"].items():
        print(f"{name:<12}{t['calls']:>7}{t['p50_ms']:>10.1f}{t['p95_ms']:>10.1f}"
              f"{t['max_ms']:>10.1f}{t['total_s']:>9.2f}{t['mean_wait_ms']:>9.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
