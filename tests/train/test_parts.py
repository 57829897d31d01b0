"""What the one-part stages share: the optimizer's decay groups, the curves PNG."""

from __future__ import annotations

import cv2
from torch import nn

from eprecon.train.parts import part_optimizer, write_curves


def test_weight_decay_on_weights_only():
    net = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4))
    opt = part_optimizer(net.parameters(), 1e-3, 0.1)
    decayed, plain = opt.param_groups
    assert decayed["weight_decay"] == 0.1 and plain["weight_decay"] == 0.0
    assert [tuple(p.shape) for p in decayed["params"]] == [(4, 3)]
    assert len(plain["params"]) == 3 and opt.defaults["lr"] == 1e-3


def test_curves_written_or_skipped(tmp_path):
    assert write_curves(tmp_path / "none.png", [], "t") is None
    out = write_curves(tmp_path / "c.png", [("loss", [1, 2, 3], [1.0, 0.5, 0.25])], "t")
    assert out is not None and cv2.imread(str(out)) is not None
    # A path that cannot be written (a file stands where its folder should) is logged,
    # not raised.
    (tmp_path / "blocker").write_text("x")
    assert write_curves(tmp_path / "blocker" / "c.png", [("loss", [1, 2], [1.0, 0.5])],
                        "t") is None
