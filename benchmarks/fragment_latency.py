"""Milliseconds per 9-keyframe fragment for each module, FLOPs, and the matmul peak.

For each preset, precision (fp32, bf16 autocast) and thread count (1, 2), the network runs
on real fragments of a held-out scene, in order (the GRU state and the scene carry over),
and each part is timed: backbone, depth prior, each reconstruction level (the level's
sparse network, GRU and heads; "recon other" is the rest: back-projection of image
features, child selection, state look-up and merge), panoptic head, and fusion into the
scene (`fuse` + incremental mesh). The median over the fragments after one warm-up
fragment is reported.

FLOPs: multiply-adds x 2 of the matrix products and convolutions, counted with
`torch.utils.flop_counter` on one fragment (the sparse convolutions are gathers + matrix
products, so they are counted too; grid sampling and gathers are not). The machine's
peak is measured as the best of a few square `torch.mm` (up to 2048^3, smaller where one
takes long: bf16 without native support) in the same precision and thread count;
"% peak" is FLOPs / time / peak.

Weights: the `--checkpoint` for its preset (the shipped `cpu` model). A preset without
trained weights (e.g. `paper`) runs with random weights and an occupancy oracle, so that
its voxel sets have a trained model's sizes: every in-view coarse voxel starts the
reconstruction, the medium and fine levels take the children of ground-truth occupied
voxels (teacher forcing without gradients), and every fine voxel goes to the panoptic
head.

`--oracle` runs every preset that way, the shipped one too: the time a fragment takes
at the voxel counts of a model whose occupancy matches the ground truth, whatever the
shipped weights predict (their voxel counts follow their own occupancy, see the model
card).

    python benchmarks/fragment_latency.py --data data/train --fragments 4
    python benchmarks/fragment_latency.py --data data/train --oracle --presets cpu paper
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch

from eprecon.machine import describe_machine, matmul_peak_gflops


class _Timer:
    """Wall time of module calls, by name (forward pre/post hooks)."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t: dict[str, float] = {}

    def attach(self, module: torch.nn.Module, name: str) -> None:
        module.register_forward_pre_hook(lambda *_: self._start(name))
        module.register_forward_hook(lambda *_: self._stop(name))

    def _start(self, name: str) -> None:
        self._t[name] = time.perf_counter()

    def _stop(self, name: str) -> None:
        self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - self._t[name]) * 1e3


def _oracle(net) -> None:
    """Random weights: start from every in-view coarse voxel, let teacher forcing pick the
    medium / fine voxels, and send every fine voxel to the panoptic head."""
    torch.nn.init.constant_(net.depth_prior.head[-1].bias, 10.0)
    for i, level in enumerate(net.recon.levels):
        torch.nn.init.zeros_(level.occ_head[-1].weight)
        bias = 10.0 if i == len(net.recon.levels) - 1 else -10.0
        torch.nn.init.constant_(level.occ_head[-1].bias, bias)


def run_preset(net, samples, oracle: bool, bf16: bool, threads: int) -> dict:
    from eprecon.fusion.mesh import empty_mesh_cache, update_mesh
    from eprecon.fusion.scene import SceneConfig, empty_scene, fuse
    from eprecon.inference import fragment_result
    from eprecon.model.network import NetworkOutput
    from eprecon.model.types import ReconState

    torch.set_num_threads(threads)
    timer = _Timer()
    for i, level in enumerate(net.recon.levels):
        timer.attach(level, f"level {i}")
    if net.depth_head is not None:
        timer.attach(net.depth_head, "depth cue")
    if net.mono is not None:
        timer.attach(net.mono, "cue network")
    if oracle:
        net.train()
        net.config = dataclasses.replace(net.config, recon=dataclasses.replace(
            net.config.recon, train_max_voxels=None))
        net.recon.config = net.config.recon
    else:
        net.eval()
    scene = empty_scene(SceneConfig(voxel_size_m=net.config.voxel_size_m))
    cache = empty_mesh_cache(scene.config)
    state = ReconState()
    rows, voxels = [], []
    ctx = (torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext())
    for s in samples:
        inp = s.input
        targets = s.targets if oracle else None
        timer.ms.clear()
        row = {}
        with torch.no_grad(), ctx:
            t = time.perf_counter()
            feats = net.encode(inp.images)
            row["backbone"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            prior = net.prior(inp, feats)
            row["depth prior"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            recon, state = net.reconstruct(inp, feats, prior, state, targets)
            recon_ms = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            pan = net.segment(inp, feats, recon)
            row["panoptic"] = (time.perf_counter() - t) * 1e3
        levels = {k: v for k, v in timer.ms.items()
                  if k.startswith("level") or k in ("depth cue", "cue network")}
        row.update(levels)
        row["recon other"] = recon_ms - sum(levels.values())
        t = time.perf_counter()
        scene, delta = fuse(scene, fragment_result(NetworkOutput(prior, recon, pan),
                                                   inp.fbv, inp.fragment_index))
        cache = update_mesh(cache, scene, delta.dirty_blocks)
        row["fusion"] = (time.perf_counter() - t) * 1e3
        row["total"] = sum(v for k, v in row.items())
        rows.append(row)
        voxels.append([lvl.coords.shape[0] for lvl in recon.levels] + [pan.coords.shape[0]])
    body = rows[1:] if len(rows) > 1 else rows
    med = {k: statistics.median(r[k] for r in body) for k in rows[0]}
    return {"ms": med, "voxels": voxels}


def with_plane_sweep(data: Path, scene: str, samples: list, image_size: tuple[int, int]
                     ) -> tuple[list, list[float]]:
    """The samples with their keyframes' plane-sweep depth as `FragmentInput.depth_m`, and
    the milliseconds each fragment's sweeps took (at the current thread count)."""
    import numpy as np

    from eprecon.data.frames import on_colour_grid
    from eprecon.geometry.mvs import MvsConfig, view_depth
    from eprecon.train.dataset import _SceneFrames

    frames = _SceneFrames(data / scene, load_depth=False, load_labels=False)
    ids = np.array(sorted(frames.color))
    loaded = frames.frames(ids)
    images = [f[0] for f in loaded]
    ks = [f[1] for f in loaded]
    poses = np.stack([f[2] for f in loaded])
    position = {int(i): n for n, i in enumerate(ids)}
    mvs = MvsConfig()
    size = (image_size[0] // 4, image_size[1] // 4)
    out, ms = [], []
    for s in samples:
        t = time.perf_counter()
        maps = []
        for fid in s.frame_ids.tolist():
            n = position[int(fid)]
            got = view_depth(images, ks, poses, n, mvs)
            maps.append(np.zeros(size, np.float32) if got is None
                        else on_colour_grid(got[0], ks[n], got[1], size))
        ms.append((time.perf_counter() - t) * 1e3)
        depth = torch.from_numpy(np.stack(maps)).unsqueeze(1)
        out.append(dataclasses.replace(s, input=dataclasses.replace(s.input, depth_m=depth)))
    return out, ms


def count_flops(net, sample, oracle: bool) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    from eprecon.model.types import ReconState

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        net(sample.input, ReconState(), sample.targets if oracle else None)
    return float(counter.get_total_flops())


def main(argv: list[str] | None = None) -> int:
    """Prints the table; a scene that cannot be read (no `gt/`, a missing `splits.json`)
    ends with a one-line error and exit code 2, not a traceback."""
    from eprecon.data.frames import DataError

    try:
        return _main(argv)
    except (DataError, FileNotFoundError) as err:
        print(f"fragment_latency: {err}", file=sys.stderr)
        return 2


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/train"))
    parser.add_argument("--scene", default=None, help="scene name (default: first test scene)")
    parser.add_argument("--fragments", type=int, default=4)
    parser.add_argument("--checkpoint", type=Path, default=Path("weights/eprecon_cpu.safetensors"))
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--oracle", action="store_true",
                        help="occupancy oracle for every preset (ground-truth voxel counts)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--no-mvs", action="store_true",
                        help="without the keyframes' plane-sweep depth")
    args = parser.parse_args(argv)

    from eprecon.model.checkpoint import load_checkpoint
    from eprecon.model.network import EPRecon
    from eprecon.model.presets import get_preset
    from eprecon.train.dataset import FragmentDataset, read_splits

    scene = args.scene or read_splits(args.data / "splits.json")["test"][0]
    # Fail on unreadable input now, not after the peak measurements.
    FragmentDataset(args.data, split=None, image_size=get_preset(args.presets[0]).image_size,
                    augment=None, scenes=[scene])
    trained = None
    if args.checkpoint.is_file():
        trained = load_checkpoint(args.checkpoint)
    print(f"machine: {describe_machine(peaks=False)}", flush=True)
    peaks = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        for prec in args.precisions:
            dtype = torch.bfloat16 if prec == "bf16" else torch.float32
            peaks[(threads, prec)] = matmul_peak_gflops(dtype)
            print(f"matmul peak {prec} {threads} thread(s): {peaks[(threads, prec)]:.1f} "
                  f"GFLOP/s", flush=True)
    table = []
    for name in args.presets:
        cfg = get_preset(name)
        oracle = args.oracle or trained is None or trained[1].name != name
        ds = FragmentDataset(args.data, split=None, image_size=cfg.image_size, augment=None,
                             scenes=[scene])
        samples = [ds.load(scene, i) for i in ds.scene_sequences()[0][1][:args.fragments]]
        for threads in args.threads:
            for prec in args.precisions:
                torch.manual_seed(0)
                if oracle:
                    net = EPRecon(cfg)
                    _oracle(net)
                else:
                    net = EPRecon(trained[1])
                    net.load_state_dict(trained[0].state_dict())
                torch.set_num_threads(threads)
                run_samples, sweep_ms = samples, None
                if not args.no_mvs:
                    run_samples, sweep_ms = with_plane_sweep(args.data, scene, samples,
                                                             cfg.image_size)
                flops = count_flops(net.eval() if not oracle else net.train(),
                                    run_samples[0], oracle)
                res = run_preset(net, run_samples, oracle, prec == "bf16", threads)
                ms = res["ms"]
                if sweep_ms is not None:
                    # Before the network, as in a run (the keyframe stage).
                    body = sweep_ms[1:] if len(sweep_ms) > 1 else sweep_ms
                    ms = {"plane sweep": statistics.median(body), **ms}
                    ms["total"] += ms["plane sweep"]
                pct = flops / (ms["total"] / 1e3) / (peaks[(threads, prec)] * 1e9) * 100
                table.append((name + (" (oracle)" if oracle else ""), prec, threads, ms,
                              flops, pct, res["voxels"]))
                print(f"{name} {prec} {threads}t: total {ms['total']:.0f} ms, depth prior "
                      f"{ms['depth prior'] / ms['total'] * 100:.0f}%, "
                      f"{flops / 1e9:.1f} GFLOP, {pct:.1f}% of peak; voxels per fragment "
                      f"(coarse, medium, fine, panoptic) {res['voxels']}", flush=True)
    keys: list[str] = []  # every module any preset has ("depth cue" only some)
    for row in table:
        keys += [k for k in row[3] if k not in keys]
    keys = [k for k in keys if k != "total"] + ["total"]
    print()
    print("| preset | prec | thr | " + " | ".join(keys) + " | GFLOP | % peak |")
    print("|" + "---|" * (len(keys) + 5))
    for name, prec, threads, ms, flops, pct, _ in table:
        print(f"| {name} | {prec} | {threads} | "
              + " | ".join(f"{ms[k]:.0f}" if k in ms else "-" for k in keys)
              + f" | {flops / 1e9:.1f} | {pct:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
