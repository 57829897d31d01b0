"""A long walk: `eprecon run` streaming for many minutes with the recording on, sampled
every few seconds (RSS of the run and of its .rrd writer's process together, the scene's
voxels, bytes written to the output folder, keyframes/s), then plotted.

The walk is one room's frames played forward and back again and again (a ScanNet-layout
folder of links, so that the poses stay continuous): once the first pass has seen the
room the scene stops growing, so memory should stay flat and throughput should not
decay. After `--minutes` the run is stopped as Ctrl-C stops it (it drains and writes its
outputs). Prints the CPU, the figures at minute 5 and at the end, and writes
`OUT/long_walk.csv` and `OUT/long_walk.png`.

    python benchmarks/long_walk.py --scene data/dev_photo/scene0000_00 --minutes 20 \\
        [--max-recording-gb 10] [--threads 2] [--out out/long_walk]
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import platform
import signal
import threading
import time
from pathlib import Path


def looped_scene(scene: Path, dst: Path, passes: int) -> int:
    """A ScanNet-layout folder at `dst` whose frames are `scene`'s forward, back, forward
    ... `passes` times (links; colour, poses and intrinsics only: a monocular run).
    Returns the frame count."""
    ids = sorted(int(p.stem) for p in (scene / "color").glob("*.jpg"))
    order = []
    for k in range(passes):
        order += ids if k % 2 == 0 else ids[::-1][1:-1]
    for sub in ("color", "pose"):
        (dst / sub).mkdir(parents=True, exist_ok=True)
    if not (dst / "intrinsic").exists():
        (dst / "intrinsic").symlink_to((scene / "intrinsic").resolve())
    for i, j in enumerate(order):
        for sub, ext in (("color", "jpg"), ("pose", "txt")):
            link = dst / sub / f"{i}.{ext}"
            if not link.exists():
                link.symlink_to((scene / sub / f"{j}.{ext}").resolve())
    return len(order)


def _rss_of(pid: str) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:  # a child that has just ended
        pass
    return 0.0


def _children(pid: str) -> list[str]:
    out = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += f.read().split()
    except OSError:
        pass
    return out


def _rss_mb() -> float:
    """This process's resident memory and its children's (the .rrd writer), MB."""
    return _rss_of("self") + _children_rss_mb()


def _children_rss_mb() -> float:
    pids, total = _children("self"), 0.0
    while pids:
        pid = pids.pop()
        total += _rss_of(pid)
        pids += _children(pid)
    return total


def _cpu_s_of(pid: str, reaped: bool) -> float:
    """User + system CPU seconds of a process (and, with `reaped`, of its children that
    have ended and been waited for: the finished .rrd writers)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:  # a child that has just ended
        return 0.0
    ticks = int(fields[11]) + int(fields[12])  # utime, stime
    if reaped:
        ticks += int(fields[13]) + int(fields[14])  # cutime, cstime
    return ticks / os.sysconf("SC_CLK_TCK")


def _cpu_s() -> float:
    """CPU seconds of the run so far: this process, its live children, its ended ones.
    Unlike wall time it does not count the time the machine gave to others, so per
    keyframe it tells the run's own cost from the machine's (a contended machine still
    makes it grow: on the 2-core EPYC it swung 0.22-0.32 s a keyframe with the control)."""
    total, pids = _cpu_s_of("self", reaped=True), _children("self")
    while pids:
        pid = pids.pop()
        total += _cpu_s_of(pid, reaped=False)
        pids += _children(pid)
    return total


def _bytes_under(folder: Path) -> int:
    total = 0
    for root, _, files in os.walk(folder):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", type=Path, required=True)
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--out", type=Path, default=Path("out/long_walk"))
    parser.add_argument("--threads", default="2")
    parser.add_argument("--max-recording-gb", type=float, default=10.0)
    parser.add_argument("--every-s", type=float, default=5.0)
    parser.add_argument("--record", default="review", choices=("full", "review", "off"),
                        help="the run's recording level (off: none, to compare)")
    args = parser.parse_args()

    import torch

    from pipeline.run import RunConfig, run

    torch.set_num_threads(int(args.threads))
    from eprecon.machine import cpu_info, describe_machine, matmul_peak_gflops

    cpu = describe_machine()
    title = (f"{cpu_info().model}, fp32 matmul peak "
             f"{matmul_peak_gflops(torch.float32):.0f} GFLOP/s")

    args.out.mkdir(parents=True, exist_ok=True)
    # Enough passes for the time at 30 frames/s (2026-12-25 this machine read 16 a second
    # of the demo room; a walk that runs out of frames ends before `--minutes`).
    n = len(list((args.scene / "color").glob("*.jpg")))
    frames = looped_scene(args.scene, args.out / "input",
                          passes=math.ceil(args.minutes * 60 * 30 / max(n - 1, 1)) + 1)
    progress: dict[str, float] = {"fragment": -1, "keyframes": 0, "voxels": 0}

    def on_fragment(p) -> None:
        progress.update(fragment=p.fragment, keyframes=p.keyframes, voxels=p.scene_voxels)

    rows: list[dict[str, float]] = []
    t0 = time.monotonic()
    done = threading.Event()

    # The machine's own speed moves over minutes (on the 2-core EPYC the fp32 peak read
    # 104 and 183 GFLOP/s within one hour): a fixed matmul timed at every
    # sample says whether a change of keyframes/s is the run's or the machine's.
    a = torch.randn(384, 384)

    def control_ms() -> float:
        t = time.perf_counter()
        for _ in range(10):
            a @ a
        return (time.perf_counter() - t) * 1e3

    # Each sample is one moment of a fragment's cycle (its tensors in flight, then the
    # heap trimmed after it): the highest RSS between samples, polled twice a second, is
    # what a memory limit meets.
    peak = {"mb": 0.0}

    def poll_peak() -> None:
        while not done.wait(0.5):
            peak["mb"] = max(peak["mb"], _rss_mb())

    def sample() -> None:
        # Left at this thread's default torch threads, the same all walk long.
        while not done.wait(args.every_s):
            t = time.monotonic() - t0
            writer = _children_rss_mb()
            rss = _rss_of("self") + writer
            high, peak["mb"] = max(peak["mb"], rss), 0.0
            rows.append({"t_s": round(t, 1), "rss_mb": round(rss, 1),
                         "rss_peak_mb": round(high, 1),
                         "rss_writer_mb": round(writer, 1),
                         "cpu_s": round(_cpu_s(), 2),
                         "control_ms": round(control_ms(), 2),
                         "scene_voxels": progress["voxels"],
                         "keyframes": progress["keyframes"],
                         "written_mb": round(_bytes_under(args.out / "run") / 1e6, 1)})
            if t >= 60.0 * args.minutes:
                os.kill(os.getpid(), signal.SIGINT)  # a Ctrl-C: drain and write
                return

    threading.Thread(target=poll_peak, daemon=True).start()
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        result = run(RunConfig(input=args.out / "input", out_dir=args.out / "run",
                               threads=int(args.threads), progress=False,
                               max_recording_gb=args.max_recording_gb,
                               rrd=args.record != "off", mcap=args.record != "off",
                               record="full" if args.record == "off" else args.record,
                               on_fragment=on_fragment))
    finally:
        done.set()
    s = result.summary
    # keyframes/s over each sampling window.
    for prev, row in zip([{"t_s": 0.0, "keyframes": 0}, *rows[:-1]], rows):
        dt = row["t_s"] - prev["t_s"]
        row["keyframes_per_s"] = round((row["keyframes"] - prev["keyframes"]) / dt, 3) \
            if dt > 0 else 0.0
    # CPU seconds per keyframe over the minute before each sample (a 5 s window holds
    # too few fragments).
    for i, row in enumerate(rows):
        first = next(r for r in rows[:i + 1] if r["t_s"] >= row["t_s"] - 60.0)
        made = row["keyframes"] - first["keyframes"]
        row["cpu_s_per_keyframe"] = round((row["cpu_s"] - first["cpu_s"]) / made, 4) \
            if made > 0 else float("nan")
    with open(args.out / "long_walk.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    def rate(lo_s: float, hi_s: float) -> float:
        inside = [r for r in rows if lo_s <= r["t_s"] <= hi_s]
        if len(inside) < 2:
            return float("nan")
        return (inside[-1]["keyframes"] - inside[0]["keyframes"]) / (
            inside[-1]["t_s"] - inside[0]["t_s"])

    def cpu_per_keyframe(lo_s: float, hi_s: float) -> float:
        inside = [r for r in rows if lo_s <= r["t_s"] <= hi_s]
        if len(inside) < 2 or inside[-1]["keyframes"] == inside[0]["keyframes"]:
            return float("nan")
        return (inside[-1]["cpu_s"] - inside[0]["cpu_s"]) / (
            inside[-1]["keyframes"] - inside[0]["keyframes"])

    def control(lo_s: float, hi_s: float) -> float:
        inside = sorted(r["control_ms"] for r in rows if lo_s <= r["t_s"] <= hi_s)
        return inside[len(inside) // 2] if inside else float("nan")

    def minute_peaks() -> dict[int, float]:
        peaks: dict[int, float] = {}
        for r in rows:
            m = int(r["t_s"] // 60)
            peaks[m] = max(peaks.get(m, 0.0), r["rss_peak_mb"])
        return peaks

    end = rows[-1]["t_s"]
    at5 = next((r for r in rows if r["t_s"] >= 300.0), rows[-1])
    after5 = [r["rss_mb"] for r in rows if r["t_s"] >= 300.0] or [at5["rss_mb"]]
    print(f"CPU: {cpu}; python {platform.python_version()}; "
          f"{args.threads} threads")
    print(f"{s['frames']} frames of {frames} listed, {s['keyframes']} keyframes, "
          f"{s['fragments']} fragments in {s['wall_s']:.0f} s; "
          f"recording {args.record}, limit {args.max_recording_gb:g} GB")
    print(f"RSS at minute 5: {at5['rss_mb']:.0f} MB; from minute 5 on: "
          f"{min(after5):.0f}-{max(after5):.0f} MB "
          f"({100 * (max(after5) / at5['rss_mb'] - 1):+.1f} % at most)")
    peaks = minute_peaks()
    later = [v for m, v in peaks.items() if m >= 5 and (m + 1) * 60 <= end] or [float("nan")]
    if 5 in peaks:
        print(f"RSS peak per minute: minute 5 {peaks[5]:.0f} MB; whole minutes from it on "
              f"{min(later):.0f}-{max(later):.0f} MB "
              f"({100 * (min(later) / peaks[5] - 1):+.1f} % to "
              f"{100 * (max(later) / peaks[5] - 1):+.1f} %)")
    print(f"keyframes/s: first 2 minutes {rate(0, 120):.2f}, minutes 2-5 {rate(120, 300):.2f}, "
          f"last 2 minutes {rate(end - 120, end):.2f}; per 5 minutes "
          + ", ".join(f"{rate(lo, lo + 300):.2f}" for lo in range(0, int(end) - 299, 300)))
    print(f"CPU seconds per keyframe (the run and its writers, the control's matmul "
          f"included, ~0.2 %): first 2 minutes {cpu_per_keyframe(0, 120):.3f}, "
          f"minutes 2-5 {cpu_per_keyframe(120, 300):.3f}, "
          f"last 2 minutes {cpu_per_keyframe(end - 120, end):.3f}")
    print(f"the machine's control (a 384 x 384 matmul 10 times; median ms): "
          f"first 2 minutes {control(0, 120):.1f}, minutes 2-5 {control(120, 300):.1f}, "
          f"last 2 minutes {control(end - 120, end):.1f}")
    print(f"scene voxels at minute 5 {at5['scene_voxels']:.0f}, at the end "
          f"{rows[-1]['scene_voxels']:.0f}; written {rows[-1]['written_mb']:.0f} MB")
    for n in s["notes"]:
        print(f"note: {n}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [r["t_s"] / 60.0 for r in rows]
    fig, axes = plt.subplots(6, 1, figsize=(8, 13), sharex=True)
    axes[0].plot(t, [r["rss_peak_mb"] for r in rows], color="tab:red", lw=0.8,
                 label="peak since the last sample")
    axes[0].plot(t, [r["rss_writer_mb"] for r in rows], color="tab:green", lw=0.8,
                 label="of it the .rrd writer's process")
    for ax, key, label in zip(axes, ("rss_mb", "scene_voxels", "written_mb",
                                     "keyframes_per_s", "cpu_s_per_keyframe",
                                     "control_ms"),
                              ("RSS (run + writer), MB", "scene voxels", "written to --out, MB",
                               "keyframes/s (5 s windows)",
                               "CPU s per keyframe (60 s windows)",
                               "machine control, ms")):
        ax.plot(t, [r[key] for r in rows], label="sample" if key == "rss_mb" else None)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower right")
    axes[-1].set_xlabel("minutes")
    axes[0].set_title(f"eprecon run, a looped walk, {args.threads} threads ({title})",
                      fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out / "long_walk.png", dpi=90)
    print(f"wrote {args.out / 'long_walk.csv'}, {args.out / 'long_walk.png'}")


if __name__ == "__main__":
    main()
