"""Data-parallel training: two CPU processes (gloo) under torchrun keep identical replicas,
in DDP itself and in `eprecon train` end to end."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from eprecon.model.checkpoint import read_checkpoint
from eprecon.model.network import EPRecon
from eprecon.train.trainer import weights_sha256
from tests.train import tiny_dataset

REPO = Path(__file__).resolve().parents[2]

# Each rank: two DDP steps where rank 0's cameras look away from the FBV (its depth prior,
# recon and panoptic parts get no voxels, so their parameters are unused on that rank
# only: find_unused_parameters).
_SCRIPT = """
import dataclasses, json, os, sys
import torch
torch.set_num_threads(1)
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from eprecon.geometry.camera import look_at
from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset
from eprecon.model.types import ReconState
from eprecon.train.ddp import broadcast_buffers, init_distributed, shutdown
from eprecon.train.trainer import weights_sha256
from tests.model.test_network import FBV, fragment, plane_targets

out = sys.argv[1]
info = init_distributed("cpu")
torch.manual_seed(0)
net = EPRecon(get_preset("tiny")).train()
ddp = DistributedDataParallel(net, find_unused_parameters=True)
opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
inp, targets = fragment(), plane_targets(FBV)
if info.rank == 0:
    away = torch.stack([look_at([10.0 + i, 10.0, 1.0], [20.0, 20.0, 1.0]) for i in range(3)])
    inp = dataclasses.replace(inp, world_from_cam=away.float())
unused = []
for _ in range(2):
    o, _ = ddp(inp, ReconState(), targets)
    net.losses(o, targets)["total"].backward()
    unused.append(sum(p.grad is None for p in net.parameters()))
    prior_voxels = int(o.prior.coords.shape[0])
    opt.step()
    opt.zero_grad()
broadcast_buffers(net, info)
del ddp
mixed = {"hash": weights_sha256(net), "grad_none": unused, "prior_voxels": prior_voxels}
with open(os.path.join(out, f"mixed{info.rank}.json"), "w") as f:
    json.dump(mixed, f)
shutdown(info)
"""


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


def _torchrun(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    """Two CPU processes under torchrun, one torch thread each. Each rank's stdout also
    goes to its own file under tmp_path/logs (`_rank_stdout`): the two interleave on the
    shared stdout."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
         "2", "--log-dir", str(tmp_path / "logs"), "--tee", "1", *args],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=180)


def _rank_stdout(tmp_path: Path, rank: int) -> str:
    (path,) = (tmp_path / "logs").glob(f"*/attempt_0/{rank}/stdout.log")
    return path.read_text()


def test_parameters_unused_on_one_rank_get_the_averaged_gradient(tmp_path):
    script = tmp_path / "ddp_mixed.py"
    script.write_text(_SCRIPT)
    proc = _torchrun([str(script), str(tmp_path)], tmp_path)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    m0, m1 = (json.loads((tmp_path / f"mixed{r}.json").read_text()) for r in (0, 1))
    assert m0["prior_voxels"] == 0 and m1["prior_voxels"] > 0
    assert m0["grad_none"] == m1["grad_none"]
    assert m0["hash"] == m1["hash"]


def test_torchrun_trains_with_the_cli_on_two_processes(data, tmp_path):
    run = tmp_path / "run"
    proc = _torchrun(["-m", "pipeline.cli", "train", "--data", str(data), "--out", str(run),
                      "--preset", "tiny", "--stage", "all", "--steps", "2",
                      "--warmup-steps", "1", "--checkpoint-every", "1", "--threads", "1",
                      "--val-scenes", "0"], tmp_path)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    # Both ranks finished the run, with the same weights.
    out0, out1 = _rank_stdout(tmp_path, 0), _rank_stdout(tmp_path, 1)
    main = re.search(r"stage all: step 2 of 2 \(done;.*\n.*weights sha256 ([0-9a-f]{64})",
                     out0)
    other = re.search(r"rank 1 of 2: step 2 \(done\), weights sha256 ([0-9a-f]{64})", out1)
    assert main and other, (out0[-3000:], out1[-3000:])
    assert main.group(1) == other.group(1)
    assert out0.count("weights sha256") == 1 and out1.count("weights sha256") == 1
    # Rank 0 alone wrote the run folder: one checkpoint of both ranks' state, one log.
    ckpt = read_checkpoint(run / "last.safetensors")
    meta = ckpt.extra["train"]
    assert meta["world_size"] == 2 and meta["step"] == 2 and len(meta["recon_levels"]) == 2
    net = EPRecon(ckpt.config)
    net.load_state_dict(ckpt.weights)
    assert weights_sha256(net) == main.group(1)
    assert (run / "final.safetensors").is_file() and (run / "train.rrd").is_file()
    rows = (run / "train.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2
    assert not list(run.glob(".*.tmp"))
    # The two ranks trained on different scenes of the same epoch.
    from eprecon.train.dataset import FragmentDataset

    ds = FragmentDataset(data, "train", ckpt.config.image_size, seed=0)
    a, b = ds.epoch_sequence(0, 0, 2), ds.epoch_sequence(0, 1, 2)
    assert a and b and {s for s, _ in a}.isdisjoint({s for s, _ in b})
