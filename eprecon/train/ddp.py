"""Data-parallel training helpers (`eprecon.train.trainer` uses them).

A run started by torchrun trains data-parallel by itself (the process group is read from
WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR and MASTER_PORT in the environment):
    torchrun --nproc_per_node 2 -m pipeline.cli train --data DATA --out OUT ...

trains the fragment stages with DistributedDataParallel: gloo on CPU, nccl on CUDA; scenes
are split across ranks, gradients averaged, rank 0 alone writes checkpoints and logs.
Every rank keeps a full replica; the replicas stay identical (same initial weights, same
averaged gradients, BatchNorm buffers broadcast from rank 0).
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in a (possibly one-process) run.

    Attributes:
        rank, world_size, local_rank: as torchrun sets them (0, 1, 0 alone).
        initialized_here: this module started the process group (and ends it).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialized_here: bool = False

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = "cpu", timeout_s: float = 1800.0) -> DistInfo:
    """Join the process group torchrun describes in the environment, if any.

    Args:
        device: "cpu" (gloo) or "cuda" (nccl; the process uses GPU LOCAL_RANK).
    Returns:
        A one-process `DistInfo` when WORLD_SIZE is unset or 1.
    """

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    if dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), local, False)
    backend = "nccl" if str(device).startswith("cuda") else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local)
    dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s))
    return DistInfo(dist.get_rank(), dist.get_world_size(), local, True)


def shutdown(info: DistInfo, clean: bool = True) -> None:
    """End the process group if `init_distributed` started it.

    Args:
        clean: every rank got here normally. The ranks then meet at a barrier first:
            a gloo rank that tears its sockets down while a peer still drains the last
            collective can make that peer abort (SIGABRT). After an error the barrier
            is skipped, since a failed peer would never arrive.
    """
    if info.initialized_here and dist.is_initialized():
        if clean:
            dist.barrier()
        dist.destroy_process_group()


def any_rank(flag: bool, info: DistInfo, device: torch.device | str = "cpu") -> bool:
    """True on every rank when `flag` is True on any (a collective: all ranks call it)."""
    if not info.distributed:
        return bool(flag)
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def mean_over_ranks(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """The mean of a tensor over ranks (a collective); the tensor itself alone."""
    if not info.distributed:
        return values
    out = values.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out / info.world_size


def broadcast_buffers(module: nn.Module, info: DistInfo) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) to every rank.

    DDP broadcasts them at the start of each forward; after the last forward each rank
    has updated them with its own batch, so they are synchronised again before saving
    or comparing replicas."""
    if not info.distributed:
        return
    for buf in module.buffers():
        dist.broadcast(buf.data, src=0)


def gather_to_main(obj: object, info: DistInfo) -> list | None:
    """Every rank's `obj` on rank 0 (None elsewhere); [obj] alone. A collective.

    Objects travel through the process group's own serialisation (in memory only,
    between the processes of one run); nothing is written to disk this way."""
    if not info.distributed:
        return [obj]
    out: list | None = [None] * info.world_size if info.is_main else None
    dist.gather_object(obj, out, dst=0)
    return out
