"""`eprecon info` and `eprecon config`: the installation, and a network's configuration.

torch and numpy are imported inside `run_info`, the model inside `run_config`:
`eprecon --help` imports this module.
"""

from __future__ import annotations

import argparse
import platform

import eprecon
from pipeline.cli.args import UserError


def configure_info(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int, default=None, help="torch threads to report with")


def run_info(args: argparse.Namespace) -> int:
    import numpy
    import torch

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(f"eprecon {eprecon.__version__}")
    print(f"python {platform.python_version()} on {platform.machine()}")
    print(f"torch {torch.__version__} (threads {torch.get_num_threads()}), "
          f"numpy {numpy.__version__}")
    print(f"cuda available: {torch.cuda.is_available()}")
    from eprecon.machine import cpu_info, matmul_peak_gflops, onednn_fp32_peak_gflops, torch_blas

    cpu = cpu_info()
    print(f"cpu: {cpu.model}, {cpu.cores} cores")
    print(f"vector extensions: {' '.join(cpu.extensions) or 'none listed'}")
    print(f"math: {torch_blas()}")
    # Measured, not looked up: the same model name runs at different speeds on
    # differently shared machines.
    # fp32 twice: torch's `mm` runs on its BLAS, whose code path on AMD CPUs can be far
    # below what the same CPU reaches through oneDNN (`onednn_fp32_peak_gflops`).
    onednn = onednn_fp32_peak_gflops()
    print(f"matmul peak at {torch.get_num_threads()} threads: fp32 "
          f"{matmul_peak_gflops(torch.float32):.0f} GFLOP/s (torch.mm, the BLAS)"
          + ("" if onednn is None else f", {onednn:.0f} GFLOP/s (oneDNN)")
          + f"; bf16 {matmul_peak_gflops(torch.bfloat16):.0f} GFLOP/s")
    return 0


def configure_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", nargs="?", default=None, metavar="show",
                        help="show: print a network's configuration as JSON (sorted keys, "
                             "every default that depends on other fields spelled out)")
    parser.add_argument("--preset", default=None, metavar="P",
                        help="a model preset (paper, cpu, tiny)")
    parser.add_argument("--checkpoint", default=None, metavar="F",
                        help="a checkpoint's configuration, migrated to the current schema "
                             "(default, without --preset: the shipped "
                             "weights/eprecon_cpu.safetensors)")


def run_config(args: argparse.Namespace) -> int:
    if args.action != "show":
        raise UserError("ACTION is required: show" if args.action is None
                        else f"unknown action {args.action!r}; the one action is show")
    if args.preset is not None and args.checkpoint is not None:
        raise UserError("give --preset or --checkpoint, not both")

    from eprecon.model.checkpoint import CheckpointError, read_checkpoint
    from eprecon.model.presets import PRESETS

    if args.preset is not None:
        if args.preset not in PRESETS:
            raise UserError(f"unknown --preset {args.preset!r}; choose from "
                            f"{', '.join(PRESETS)}")
        config = PRESETS[args.preset]
    else:
        from pipeline.run import shipped_checkpoint

        path = args.checkpoint if args.checkpoint is not None else shipped_checkpoint()
        try:
            config = read_checkpoint(path).config
        except CheckpointError as err:
            raise UserError(str(err)) from None
    print(config.resolved().to_json())
    return 0
