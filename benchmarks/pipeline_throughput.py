"""End-to-end throughput of `eprecon run`: keyframes per second, per-stage latency, memory,
in every mode (threaded / `--sync`, `--record full / review / off`) on one input.

    .venv/bin/python benchmarks/pipeline_throughput.py                  # 300-frame video
    .venv/bin/python benchmarks/pipeline_throughput.py --frames 30 --checkpoint CKPT
    .venv/bin/python benchmarks/pipeline_throughput.py --modes threaded:review

Generates (once, into --work) a room walk in ScanNet's layout with its video, or takes
--scene, and runs `eprecon run VIDEO --poses SCENE/pose --intrinsics ...` in a fresh
process per mode, with the shipped weights or --checkpoint. Prints the machine, then per
mode the wall time, keyframes/s, peak RSS and recording size, each mode's time against
`sync:off` (one stage at a time, nothing recorded), and the per-stage p50 / p95 / max
process times of the first mode. With `--rounds N` every mode runs N times, in turn and
in reverse order every other round (this machine's speed drifts over minutes, and the
first run of a series meets cold caches), and each mode's figures are those of its
median run, its range of wall times beside. Targets on 2 cores: >= 6 keyframes/s where
the 2-thread fp32 matmul peak is >= 150 GFLOP/s (>= 3 on the slower AVX2 machines),
<= 2 GB for a 10 m x 10 m room.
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
TARGET_PEAK_MB = 2048.0
MODES = ("threaded:review", "threaded:full", "threaded:off", "sync:review", "sync:full",
         "sync:off")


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
    parser.add_argument("--modes", nargs="+", default=list(MODES), metavar="GRAPH:LEVEL",
                        help=f"threaded|sync : full|review|off (default: {' '.join(MODES)})")
    parser.add_argument("--rounds", type=int, default=1,
                        help="runs of every mode, alternating the order (default 1)")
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
    for mode in args.modes:
        graph, _, level = mode.partition(":")
        if graph not in ("threaded", "sync") or level not in ("full", "review", "off"):
            parser.error(f"--modes: {mode!r} is not threaded|sync:full|review|off")
    import torch

    from eprecon.machine import describe_machine

    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {describe_machine()}", flush=True)
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    runs: dict[str, list[tuple[dict, float]]] = {mode: [] for mode in args.modes}
    for r in range(args.rounds):
        for mode in (args.modes if r % 2 == 0 else args.modes[::-1]):
            run = _run_mode(args, scene, mode)
            if run is None:
                return 1
            runs[mode].append(run)
    # Each mode's median run (by wall time), and the range of its wall times.
    rows = {mode: sorted(rs, key=lambda x: x[0]["wall_s"])[(len(rs) - 1) // 2]
            for mode, rs in runs.items()}
    spread = {mode: (min(x[0]["wall_s"] for x in rs), max(x[0]["wall_s"] for x in rs))
              for mode, rs in runs.items()}
    base = rows.get("sync:off")
    s = next(iter(rows.values()))[0]
    print()
    print(f"input: {s['frames']} frames of {scene / 'video.mp4'}, given poses; "
          f"{s['keyframes']} keyframes, {s['fragments']} fragments; model {s['model']}, "
          f"{s['threads']} torch threads, bf16 {s.get('bf16')}; "
          f"{args.rounds} round(s), the median run of each mode")
    print(f"{'mode':<17}{'wall s':>8}{'range s':>13}{'keyframes/s':>13}{'peak MB':>9}"
          f"{'recording MB':>14}{'vs sync:off':>13}{'update s p50/p90':>18}")
    for mode, (summary, recorded_mb) in rows.items():
        ratio = f"{summary['wall_s'] / base[0]['wall_s']:.2f}x" if base else "-"
        lat = summary.get("update_latency_s")
        lat = f"{lat['p50']:.1f} / {lat['p90']:.1f}" if lat else "-"
        lo, hi = spread[mode]
        print(f"{mode:<17}{summary['wall_s']:>8.1f}{f'{lo:.1f}-{hi:.1f}':>13}"
              f"{summary['keyframes_per_s']:>13.2f}"
              f"{summary['peak_rss_mb']:>9.0f}{recorded_mb:>14.1f}{ratio:>13}{lat:>18}")
    print("update s: from a fragment's last keyframe leaving the keyframe stage to its "
          "scene update")
    print(f"targets: >= {TARGET_KEYFRAMES_PER_S:g} keyframes/s (>= 3 on AVX2-only CPUs), "
          f"peak <= {TARGET_PEAK_MB:.0f} MB")
    print()
    print(f"stages of {next(iter(rows))}:")
    print(f"{'stage':<12}{'calls':>7}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}"
          f"{'total s':>9}{'wait ms':>9}")
    for name, t in s["stages"].items():
        print(f"{name:<12}{t['calls']:>7}{t['p50_ms']:>10.1f}{t['p95_ms']:>10.1f}"
              f"{t['max_ms']:>10.1f}{t['total_s']:>9.2f}{t['mean_wait_ms']:>9.1f}")
    return 0


def _run_mode(args: argparse.Namespace, scene: Path, mode: str
              ) -> tuple[dict, float] | None:
    """`eprecon run` in a fresh process in `mode`: (its summary.json, recording MB)."""
    graph, _, level = mode.partition(":")
    out = args.work / f"out_{graph}_{level}"
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(scene / "video.mp4"),
           "--poses", str(scene / "pose"),
           "--intrinsics", str(scene / "intrinsic" / "intrinsic_color.txt"),
           "--out", str(out), "--record", level]
    if args.checkpoint:
        cmd += ["--checkpoint", str(args.checkpoint)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if graph == "sync":
        cmd.append("--sync")
    if args.overlap_model:
        cmd.append("--overlap-model")
    if args.bf16:
        cmd.append("--bf16")
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    proc = subprocess.run(cmd, cwd=Path(__file__).resolve().parent.parent,
                          stdout=subprocess.DEVNULL)
    if proc.returncode != 0:
        print(f"eprecon run ({mode}) failed with exit code {proc.returncode}",
              file=sys.stderr)
        return None
    recorded = sum(p.stat().st_size for p in out.glob("recording.*")) / 1e6
    return json.loads((out / "summary.json").read_text()), recorded


if __name__ == "__main__":
    sys.exit(main())
