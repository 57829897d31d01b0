"""Poses from the video alone: `eprecon run VIDEO --intrinsics K` (structure from motion)
against the same video with its true poses.

    .venv/bin/python benchmarks/sfm.py                        # a 150-frame walk + kitchen
    .venv/bin/python benchmarks/sfm.py --walks 150 600 --seed 31 --threads 2
    .venv/bin/python benchmarks/sfm.py --walks --kitchen ../shared/data/7scenes_redkitchen

Inputs: generated room walks (`--walks` frame counts, default preset, `--seed`; made once
into --work, with their video) and the shared real kitchen's `video.mp4` with its
`intrinsics.txt` (its `poses.txt` only to score). Per input, two runs in this process:
given poses and SfM. Prints, per input:

- posed frames, and whether the last frame has a pose (tracked to the end);
- trajectory error of the SfM poses against the given run's (the truth, gravity-aligned
  as the run used it): ATE RMSE after the best similarity, the scale error |s - 1| of
  that similarity, the up-axis error (deg) and the ATE after the best rigid motion
  (metric errors count);
- the mesh F-score at 5 cm of both runs against the surface of the input's depth images
  (placed by the true poses), the SfM mesh first moved by that similarity; the prediction
  is culled to what the true cameras saw within 3 m (`real_sequence.score_mesh`);
- keyframes/s end to end and the pose stage's p50 ms a frame;
- how the SfM run got its scale and up axis (its summary).
Targets: 150-frame walks ATE <= 3 cm, scale error <= 5 %, F within 0.05 of given poses;
600-frame walks tracked to the end; the kitchen tracked, ATE <= 5 cm, F within 0.10;
>= 3 keyframes/s end to end.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_sequence import reference_points, run_poses, score_mesh

KITCHEN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes_redkitchen"


def make_walk(work: Path, frames: int, seed: int) -> Path:
    """A generated room walk (default preset, 640 x 480) with its video, reused when there."""
    from eprecon.data.synthetic import generate_scene

    scene = work / f"walk_{frames}f_s{seed}" / "scene0000_00"
    if not (scene / "scene.json").is_file():
        t0 = time.perf_counter()
        scene = generate_scene(scene.parent, 0, frames=frames, seed=seed, preset="default")
        print(f"generated {scene} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return scene


def run(args: list[str], out: Path, threads: str) -> dict:
    """`eprecon run` in this process, nothing recorded; its summary.json."""
    from pipeline.cli import main as cli

    code = cli(["run", *args, "--out", str(out), "--record", "off", "--no-rrd",
                "--threads", threads])
    if code != 0:
        raise SystemExit(f"eprecon run {' '.join(args)} exited {code}")
    return json.loads((out / "summary.json").read_text())


def score(name: str, scene: Path, video: Path, intrinsics: Path, poses: Path, out: Path,
          threads: str, reuse_given: bool = False) -> dict:
    from eprecon.data.readers import open_sequence
    from eprecon.geometry.alignment import align_sim3, trajectory_error
    from eprecon.geometry.ply import read_ply

    if reuse_given and (out / "given" / "summary.json").is_file():
        # The reference does not change with the SfM: an earlier run of it serves.
        given_s = json.loads((out / "given" / "summary.json").read_text())
    else:
        given_s = run([str(video), "--poses", str(poses), "--intrinsics", str(intrinsics)],
                      out / "given", threads)
    sfm_s = run([str(video), "--intrinsics", str(intrinsics)], out / "sfm", threads)
    truth, est = run_poses(out / "given"), run_poses(out / "sfm")
    common = sorted(set(truth) & set(est))
    row = {"input": name, "frames": len(truth), "posed": len(est),
           "tracked_to_end": bool(truth) and max(truth) in est,
           "kf_per_s": sfm_s["keyframes_per_s"], "kf_per_s_given": given_s["keyframes_per_s"],
           "pose_p50_ms": sfm_s["stages"]["pose"]["p50_ms"],
           "scale_from": sfm_s["pose"]["scale_from"], "up_from": sfm_s["pose"]["up_from"]}
    frames = [SimpleNamespace(intrinsics=f.intrinsics, world_from_cam=truth[f.index])
              for f in open_sequence(scene, load_depth=False) if f.index in truth]
    gt_points = reference_points(scene, truth)
    row["f_given"] = score_mesh(read_ply(out / "given" / "mesh.ply"), gt_points,
                                frames)["fscore"]
    if len(common) >= 3:
        e = np.stack([est[i] for i in common])
        g = np.stack([truth[i] for i in common])
        row.update(trajectory_error(e, g))
        s, r, t = align_sim3(e[:, :3, 3], g[:, :3, 3])
        mesh = read_ply(out / "sfm" / "mesh.ply")
        moved = dataclasses.replace(
            mesh, vertices=(s * mesh.vertices.astype(np.float64) @ r.T + t).astype(np.float32))
        row["f_sfm"] = score_mesh(moved, gt_points, frames)["fscore"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--walks", type=int, nargs="*", default=[150],
                        help="frame counts of generated walks (none: only the kitchen)")
    parser.add_argument("--seed", type=int, default=31, help="generator seed of the walks")
    parser.add_argument("--kitchen", type=Path, default=KITCHEN,
                        help="a folder with video.mp4, intrinsics.txt, poses.txt and the "
                             "frames in ScanNet layout; 'none' to skip")
    parser.add_argument("--work", type=Path, default=Path("out/sfm"))
    parser.add_argument("--threads", default="2")
    parser.add_argument("--reuse-given", action="store_true",
                        help="reuse the given-pose runs already under --work")
    args = parser.parse_args(argv)

    from eprecon.machine import describe_machine

    print(f"machine: {describe_machine()}", flush=True)
    rows = []
    for n in args.walks:
        scene = make_walk(args.work, n, args.seed)
        rows.append(score(f"walk {n}f s{args.seed}", scene, scene / "video.mp4",
                          scene / "intrinsic" / "intrinsic_color.txt", scene / "pose",
                          args.work / f"run_walk{n}", args.threads, args.reuse_given))
    if str(args.kitchen) != "none" and (args.kitchen / "video.mp4").is_file():
        nested = [p for p in sorted(args.kitchen.iterdir()) if (p / "color").is_dir()]
        rows.append(score("kitchen", nested[0], args.kitchen / "video.mp4",
                          args.kitchen / "intrinsics.txt", args.kitchen / "poses.txt",
                          args.work / "run_kitchen", args.threads, args.reuse_given))
    print(f"{'input':<16}{'posed':>9}{'to end':>7}{'ATE cm':>8}{'scale %':>8}{'up deg':>7}"
          f"{'SE3 cm':>8}{'F sfm':>7}{'F given':>8}{'kf/s':>6}{'pose ms':>8}")
    for r in rows:
        ate = r.get("ate_rmse_m", float("nan")) * 100
        print(f"{r['input']:<16}{r['posed']:>5}/{r['frames']:<3}{r['tracked_to_end']!s:>7}"
              f"{ate:>8.1f}{100 * r.get('scale_error', float('nan')):>8.1f}"
              f"{r.get('up_error_deg', float('nan')):>7.1f}"
              f"{100 * r.get('ate_se3_rmse_m', float('nan')):>8.1f}"
              f"{r.get('f_sfm', float('nan')):>7.3f}{r['f_given']:>8.3f}{r['kf_per_s']:>6.2f}"
              f"{r['pose_p50_ms']:>8.0f}")
        print(f"{'':<16}scale: {r['scale_from']}; up: {r['up_from']}")
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "sfm.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
