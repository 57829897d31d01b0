"""Quality of a checkpoint on held-out scenes, scored by `eprecon eval`.

Reconstructs every scene of a split (default: `test` of the dataset's splits.json, rooms
never seen in training) with `eprecon.inference` and prints the metrics table under each
label protocol of `eprecon eval` (`--protocols`, default `seen` and `benchmark`); with
`--ablations` also the inference-time Table V variants that need no retraining:

- `no_depth_prior` / `with_depth_prior`: the other setting of the network's
  `use_depth_prior` with the same weights (`no_depth_prior`: the coarse level starts from
  every coarse voxel a view sees, as NeuralRecon does; `with_depth_prior`: from the depth
  prior's voxels above its threshold);
- `classes_from_queries`: for a model with a per-voxel semantic head, voxels take their
  query's class (Mask2Former's inference) instead of the head's (and the scene keeps the
  newest fragment's class, as in `newest_classes`: the class votes sum the head's
  probabilities);
- `no_semantic_cue`: for a model with a semantic cue, the voxel semantic head alone (the
  views' classes not added);
- `cue_classes_only`: for such a model, the other way round: the voxel semantic head's
  logits zeroed, so each voxel's classes are the views' (the cue's) alone. With
  `no_semantic_cue` it splits the classes into what the voxel features and what the
  images give, at inference, with the same weights (Table V retrains instead);
- `query_instances`: the paper's instances: each fragment's mask-transformer query
  instances, fused across fragments by the paper's rule (same class, voxel IoU > 0.05),
  instead of the published scene's connected components (`SceneConfig.regroup_min_voxels`
  0);
- `query_and_fragment_components`: as `query_instances`, with each fragment's thing
  voxels that no query claims grouped into instances by connected components of one
  class (`PanopticConfig.component_min_voxels` 1000) before the fusion;
- `no_refiner`: for a model with a scene refiner, the scene's classes as the fragments
  gave them (and, as `SceneConfig.regroup_by_class` then says, instances from thing
  voxels of any class);
- `newest_classes`: the scene's classes before the refiner are the newest fragment's at
  each voxel, not those of the class probabilities all fragments summed there
  (`SceneConfig.vote_classes` off).

The Table V variants "voxel features only" / "image features only" change the network
(`PanopticConfig.features_from`) and need a model trained that way: pass such a
checkpoint as --checkpoint.

    python benchmarks/quality.py --data data/train --checkpoint weights/eprecon_cpu.safetensors
    python benchmarks/quality.py --scenes data/heldout/scene0000_00 ... --out out/quality
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("weights/eprecon_cpu.safetensors"))
    parser.add_argument("--data", type=Path, help="dataset folder with splits.json")
    parser.add_argument("--split", default="test")
    parser.add_argument("--scenes", type=Path, nargs="*", default=[],
                        help="scene folders (instead of --data/--split)")
    parser.add_argument("--max-scenes", type=int, default=None)
    parser.add_argument("--out", type=Path, default=Path("out/quality"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--ablations", action="store_true")
    parser.add_argument("--sensor-depth", action="store_true",
                        help="RGB-D: the depth cue takes the scenes' depth images "
                             "(InferenceConfig.sensor_depth); default monocular")
    parser.add_argument("--no-mvs", action="store_true",
                        help="monocular without the keyframes' plane-sweep depth "
                             "(InferenceConfig.mvs None: the network's own depth cue)")
    parser.add_argument("--only", default=None,
                        help="comma-separated variant names to run (default: all)")
    parser.add_argument("--protocols", default="seen,benchmark",
                        help="comma-separated label protocols of `eprecon eval` to score "
                             "(default: seen,benchmark)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from eprecon.eval.evaluate import EvalConfig, evaluate_many, write_metrics
    from eprecon.eval.report import format_table
    from eprecon.inference import load_model
    from eprecon.train.dataset import read_splits
    from eprecon.train.validate import predict_scene_dir

    scenes = list(args.scenes)
    if args.data is not None:
        splits = read_splits(args.data / "splits.json")
        scenes += [args.data / name for name in splits[args.split]]
    if args.max_scenes:
        scenes = scenes[:args.max_scenes]
    if not scenes:
        parser.error("no scenes: give --data or --scenes")
    # Each scene's prediction is written under its folder's name: two of one name would
    # overwrite each other's and both be scored on the last one.
    names = [s.name for s in scenes]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        parser.error(f"scenes of the same folder name {twice}: their predictions would "
                     f"share one folder under --out; score them in separate runs")
    net = load_model(args.checkpoint)
    variants = {"full": net}
    # Variants that change the scene's settings, not the network.
    # The class votes sum the voxel head's probabilities whatever a fragment's classes
    # came from, so the queries' classes reach the scene only without them.
    scene_overrides = {"newest_classes": {"vote_classes": False},
                       "classes_from_queries": {"vote_classes": False},
                       "query_instances": {"regroup_min_voxels": 0},
                       "query_and_fragment_components": {"regroup_min_voxels": 0}}
    if args.ablations:
        variants.update(ablation_variants(net))
    if args.only:
        wanted = [v.strip() for v in args.only.split(",") if v.strip()]
        unknown = sorted(set(wanted) - set(variants))
        if unknown:
            parser.error(f"--only: unknown variants {unknown}; this checkpoint has "
                         f"{sorted(variants)}")
        variants = {k: v for k, v in variants.items() if k in wanted}
    protocols = [p.strip() for p in args.protocols.split(",") if p.strip()]
    configs = {}
    for protocol in protocols:
        try:
            configs[protocol] = EvalConfig(protocol=protocol)
        except ValueError as err:
            parser.error(f"--protocols: {err}")
    results = {}
    for name, model in variants.items():
        out = args.out / name
        pairs = []
        t0 = time.perf_counter()
        for scene in scenes:
            t = time.perf_counter()
            pred = predict_scene_dir(model, scene, out, sensor_depth=args.sensor_depth,
                                     mvs=not args.no_mvs,
                                     scene_overrides=scene_overrides.get(name))
            print(f"[{name}] {scene.name}: reconstructed in {time.perf_counter() - t:.1f} s",
                  flush=True)
            pairs.append((pred, scene))
        recon_s = time.perf_counter() - t0
        results[name] = {}
        for protocol, config in configs.items():
            evals, summary = evaluate_many(pairs, config)
            print(f"== {name} ({len(scenes)} scenes, {recon_s:.0f} s reconstruction; "
                  f"protocol {protocol})")
            print(format_table([e.row for e in evals], summary))
            write_metrics(out / f"metrics_{protocol}.json", evals, summary, config)
            results[name][protocol] = {k: summary.get(k) for k in
                                       ("fscore", "precision", "recall", "acc_cm",
                                        "comp_cm", "miou", "ap", "ap50", "ap25", "pq",
                                        "pq_things", "pq_stuff")}
    print(json.dumps(results, indent=1, default=str))
    (args.out / "summary.json").write_text(json.dumps(results, indent=1, default=str))
    return 0


def ablation_variants(net):
    """The inference-time variants of `net` (an eval-mode `EPRecon`) that `--ablations`
    scores, by name; each is a new model (or `net` itself where only the scene's settings
    change), and `net` is left as it was."""
    from eprecon.model.network import EPRecon

    def variant(cfg):
        model = EPRecon(cfg)
        state = net.state_dict()
        # A variant without a head (the semantic cue's) leaves its weights out.
        model.load_state_dict({k: v for k, v in state.items()
                               if k in model.state_dict()})
        return model.eval()

    pan = net.config.panoptic
    variants = {}
    name = "with_depth_prior" if not net.config.use_depth_prior else "no_depth_prior"
    variants[name] = variant(dataclasses.replace(
        net.config, use_depth_prior=not net.config.use_depth_prior))
    # The variants of the paper's queries run them whatever the network's own setting
    # (`PanopticConfig.run_queries`).
    if pan.semantic_from == "voxels":
        variants["classes_from_queries"] = variant(dataclasses.replace(
            net.config, panoptic=dataclasses.replace(pan, semantic_from="queries",
                                                     run_queries=True)))
    if pan.semantic_cue and net.panoptic.uses_semantic_cue:
        variants["no_semantic_cue"] = variant(dataclasses.replace(
            net.config, panoptic=dataclasses.replace(pan, semantic_cue=False)))
        # The other half of "no_semantic_cue": the voxel semantic head's logits zeroed,
        # so every voxel's class distribution is the views' (the cue's) alone.
        cue_only = variant(net.config)
        with torch.no_grad():
            cue_only.panoptic.semantic_head.weight.zero_()
            cue_only.panoptic.semantic_head.bias.zero_()
        variants["cue_classes_only"] = cue_only
    if net.config.refiner is not None:
        variants["no_refiner"] = variant(dataclasses.replace(net.config, refiner=None))
    variants["newest_classes"] = net
    variants["query_instances"] = variant(dataclasses.replace(
        net.config, panoptic=dataclasses.replace(pan, component_min_voxels=0,
                                                 run_queries=True)))
    if pan.semantic_from == "voxels":
        variants["query_and_fragment_components"] = variant(dataclasses.replace(
            net.config, panoptic=dataclasses.replace(pan, component_min_voxels=1000,
                                                     run_queries=True)))
    return variants


if __name__ == "__main__":
    raise SystemExit(main())
