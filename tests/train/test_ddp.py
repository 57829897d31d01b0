"""Data-parallel training: two CPU processes (gloo) under torchrun keep identical replicas."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from eprecon.model.checkpoint import read_checkpoint
from eprecon.model.network import EPRecon
from eprecon.train.fragments import TrainConfig
from eprecon.train.trainer import weights_sha256
from tests.train import tiny_dataset

REPO = Path(__file__).resolve().parents[2]

# Each rank: (1) two DDP steps where rank 0's cameras look away from the FBV (its depth
# prior, recon and panoptic parts get no voxels, so their parameters are unused on that
# rank only: find_unused_parameters), then (2) `train()` itself, detecting WORLD_SIZE.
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
from eprecon.train.fragments import TrainConfig, train
from eprecon.train.trainer import weights_sha256
from tests.model.test_network import FBV, fragment, plane_targets

out = sys.argv[2]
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
mixed = {"hash": weights_sha256(net), "grad_none": unused, "prior_voxels": prior_voxels}
with open(os.path.join(out, f"mixed{info.rank}.json"), "w") as f:
    json.dump(mixed, f)
shutdown(info)
"""

# train() in a process of its own: re-initialising a process group in the process that
# just destroyed one can race on the rendezvous store's port and hang.
_TRAIN_SCRIPT = """
import json, os, sys
import torch
torch.set_num_threads(1)
from eprecon.train.fragments import TrainConfig, train

out = sys.argv[2]
cfg = TrainConfig.from_dict(json.loads(sys.argv[1]))
r = train(cfg)
with open(os.path.join(out, f"rank{r.rank}.json"), "w") as f:
    json.dump({"hash": r.weights_sha256, "rank": r.rank, "world": r.world_size,
               "step": r.step, "stopped": r.stopped, "checkpoint": str(r.checkpoint),
               "final": str(r.final)}, f)
"""


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


def test_two_processes_keep_identical_replicas(data, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    cfg = TrainConfig(str(data), str(run), preset="tiny", stage="all", max_steps=3,
                      warmup_steps=1, checkpoint_every_steps=1, progress=False, seed=0)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    for name, text in (("ddp_mixed.py", _SCRIPT), ("ddp_train.py", _TRAIN_SCRIPT)):
        script = tmp_path / name
        script.write_text(text)
        proc = subprocess.run(
            [sys.executable, "-m", "torch.distributed.run", "--standalone",
             "--nproc_per_node", "2", str(script), json.dumps(cfg.to_dict()), str(run)],
            env=env, cwd=REPO, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (name, proc.stdout[-3000:], proc.stderr[-3000:])
    ranks = [json.loads((run / f"rank{r}.json").read_text()) for r in (0, 1)]

    # (1) Parameters unused on one rank only still get the averaged gradient there.
    m0, m1 = (json.loads((run / f"mixed{r}.json").read_text()) for r in (0, 1))
    assert m0["prior_voxels"] == 0 and m1["prior_voxels"] > 0
    assert m0["grad_none"] == m1["grad_none"]
    assert m0["hash"] == m1["hash"]

    # (2) train(): same weights on both ranks, and in rank 0's checkpoint.
    assert [r["rank"] for r in ranks] == [0, 1] and {r["world"] for r in ranks} == {2}
    assert ranks[0]["hash"] == ranks[1]["hash"]
    assert all(r["step"] == 3 and r["stopped"] == "done" for r in ranks)
    assert ranks[1]["checkpoint"] == "None" and ranks[1]["final"] == "None"
    ckpt = read_checkpoint(run / "last.safetensors")
    meta = ckpt.extra["train"]
    assert meta["world_size"] == 2 and len(meta["recon_levels"]) == 2
    net = EPRecon(ckpt.config)
    net.load_state_dict(ckpt.weights)
    assert weights_sha256(net) == ranks[0]["hash"]
    rows = (run / "train.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3  # one writer: rank 0
    assert not list(run.glob(".*.tmp"))
    # The two ranks trained on different scenes of the same epoch.
    from eprecon.train.dataset import FragmentDataset

    ds = FragmentDataset(data, "train", (48, 64), cfg.augment, seed=0)
    a, b = ds.epoch_sequence(0, 0, 2), ds.epoch_sequence(0, 1, 2)
    assert {s for s, _ in a}.isdisjoint({s for s, _ in b})
