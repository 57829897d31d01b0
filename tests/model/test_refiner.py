"""The scene refiner: context features (known answers, shapes, bad input) and its MLP."""

from __future__ import annotations

import math

import pytest
import torch

from eprecon.data.labels import NUM_CLASSES, SCANNET20_IDS
from eprecon.model.refiner import (
    RefinerConfig,
    SceneRefiner,
    class_index,
    join_refiners,
    refiner_features,
)

WALL, FLOOR, CHAIR = 1, 2, 5
NC = NUM_CLASSES + 1


def box(lo, hi):
    axes = [torch.arange(a, b) for a, b in zip(lo, hi)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)


def slab(n=10):
    """Floor voxels at z = 0 and 1, surface between them (TSDF rising with z)."""
    c = box((0, 0, 0), (n, n, 2))
    return c, (c[:, 2].float() - 0.5) / 3.0


def group(feats, cfg, g):
    """Class histogram and log-count of context group g (boxes, column above, below)."""
    start = NC + g * (NC + 1)
    return feats[:, start:start + NC], feats[:, start + NC]


def test_class_index_maps_nyu40_to_benchmark_order():
    ids = torch.tensor([0, 1, 2, 39, 40, 3, 255, 300, -4])
    out = class_index(ids)
    assert out.tolist()[:3] == [0, 1, 2]
    assert out[3] == SCANNET20_IDS.index(39) + 1 and out[4] == 0  # 40 is not one of the 20
    assert out[6] == 0 and out[7] == 0 and out[8] == 0


def test_feature_shapes_and_width():
    cfg = RefinerConfig()
    c, t = slab()
    f = refiner_features(c, t, torch.full((len(c),), FLOOR), 0.04, 0, cfg)
    assert f.shape == (len(c), cfg.num_features) and f.dtype == torch.float32
    assert torch.isfinite(f).all()
    small = RefinerConfig(box_cells=(1,), column_cells=3, column_height_cells=2)
    assert refiner_features(c, t, torch.full((len(c),), FLOOR), 0.04, 0, small).shape[1] \
        == small.num_features == NC * 4 + 3 + 8


def test_known_answer_on_a_floor_with_a_chair_on_it():
    cfg = RefinerConfig(cell_voxels=2, box_cells=(1, 3), column_cells=3, column_height_cells=4)
    floor, ft = slab(10)
    chair = box((4, 4, 2), (6, 6, 6))  # a 2 x 2 x 4 voxel post standing on the floor
    coords = torch.cat([floor, chair])
    tsdf = torch.cat([ft, torch.zeros(len(chair))])
    sem = torch.cat([torch.full((len(floor),), FLOOR), torch.full((len(chair),), CHAIR)])
    f = refiner_features(coords, tsdf, sem, 0.04, 1, cfg)
    # Own class one-hot.
    assert torch.equal(f[:, :NC].argmax(1), class_index(sem))
    i_floor = 0  # voxel (0, 0, 0): a corner of the floor, cell (0, 0, 0)
    hist, _ = group(f, cfg, 0)  # its own cell: 8 floor voxels, nothing else
    assert hist[i_floor, FLOOR] == 1.0 and hist[i_floor].sum() == pytest.approx(1.0)
    # The chair's lowest voxel (4, 4, 2) is in cell (2, 2, 1): the 3-cell box around it
    # holds the chair's cells z 0..2 (z = 2, 3 in voxels: 2 x 2 x 2 = 8 voxels of cell 1,
    # and cell 2's 8 at z = 4, 5) and floor cells z 0 (floor voxels at x, y 2..7: 36 x 2).
    j = len(floor)
    hist, logn = group(f, cfg, 1)
    n_chair, n_floor = 16, 6 * 6 * 2
    assert hist[j, CHAIR] == pytest.approx(n_chair / (n_chair + n_floor))
    assert hist[j, FLOOR] == pytest.approx(n_floor / (n_chair + n_floor))
    vol = 27 * 8
    assert float(logn[j]) == pytest.approx(math.log1p(88) / math.log1p(vol), rel=1e-5)
    # Columns: above the floor corner nothing; below the chair's bottom voxel the floor.
    above, na = group(f, cfg, 2)
    below, nb = group(f, cfg, 3)
    assert above[i_floor].sum() == 0 and na[i_floor] == 0
    assert below[j, FLOOR] == 1.0 and nb[j] > 0
    geo = f[:, -8:]
    # Height above the floor (z index 1) in metres, the normal's z, the distance to the
    # scene's horizontal edge.
    assert geo[i_floor, 0] == pytest.approx(-0.04)
    assert geo[j, 0] == pytest.approx(0.04)
    assert geo[i_floor, 4] == pytest.approx(1.0)
    assert geo[i_floor, 5] == 0.0 and geo[j, 5] == pytest.approx(4 * 0.04)
    assert geo[:, 7].tolist() == pytest.approx(tsdf.tolist())


def test_without_a_floor_heights_start_at_the_lowest_voxel():
    c, t = slab(4)
    f = refiner_features(c + torch.tensor([0, 0, 7]), t, torch.full((len(c),), FLOOR), 0.05,
                         None)
    assert f[:, -8].min() == 0.0 and f[:, -8].max() == pytest.approx(0.05)


def test_empty_scene_gives_no_rows():
    f = refiner_features(torch.zeros(0, 3, dtype=torch.int64), torch.zeros(0),
                         torch.zeros(0, dtype=torch.int64), 0.04, None)
    assert f.shape == (0, RefinerConfig().num_features)
    assert SceneRefiner().classes(f).shape == (0,)


def test_bad_input_is_a_value_error():
    c, t = slab(3)
    s = torch.full((len(c),), FLOOR)
    with pytest.raises(ValueError, match="coords"):
        refiner_features(c[:, :2], t, s, 0.04, 0)
    with pytest.raises(ValueError, match="tsdf and semantic"):
        refiner_features(c, t[:-1], s, 0.04, 0)
    with pytest.raises(ValueError, match="voxel_size_m"):
        refiner_features(c, t, s, 0.0, 0)
    with pytest.raises(ValueError, match="odd"):
        RefinerConfig(box_cells=(2,))
    with pytest.raises(ValueError):
        RefinerConfig(dropout=1.0)
    with pytest.raises(ValueError, match="features must be"):
        SceneRefiner()(torch.zeros(3, 5))


def test_refiner_gradients_and_classes():
    torch.manual_seed(0)
    cfg = RefinerConfig(hidden=16)
    net = SceneRefiner(cfg)
    c, t = slab(6)
    f = refiner_features(c, t, torch.full((len(c),), FLOOR), 0.04, 1, cfg)
    net.set_normalisation(f)
    assert torch.allclose(net.feature_mean, f.mean(0))
    logits = net(f)
    assert logits.shape == (len(c), NUM_CLASSES)
    torch.nn.functional.cross_entropy(logits, torch.full((len(c),), 1)).backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)
    # classes(): NYU40 ids of the argmax, batched the same as whole.
    with torch.no_grad():
        net.mlp[-1].bias.fill_(0)
        net.mlp[-1].weight.fill_(0)
        net.mlp[-1].bias[4] = 5.0  # training id 4 = chair
    net.eval()
    ids = net.classes(f, batch=7)
    assert ids.tolist() == [CHAIR] * len(c)


def test_join_refiners_known_answer_names_and_round_trip(tmp_path):
    import dataclasses

    from eprecon.model.checkpoint import load_checkpoint, save_checkpoint
    from eprecon.model.network import EPRecon
    from eprecon.model.presets import get_preset

    cfg = RefinerConfig(hidden=8)
    torch.manual_seed(0)
    a, b, c = (SceneRefiner(cfg) for _ in range(3))
    for i, r in enumerate((a, b, c)):
        r.feature_mean.fill_(0.1 * i)  # each keeps its own normalisation
        r.eval()
    x = torch.randn(6, cfg.num_features)
    ab = join_refiners([a, b])
    want = (a(x).log_softmax(1) + b(x).log_softmax(1)) / 2
    assert torch.allclose(ab(x), want, atol=1e-6)
    # The first member keeps a single refiner's names: old weights load into member 0.
    names = set(ab.state_dict())
    assert set(a.state_dict()) <= names and any(n.startswith("members.0.") for n in names)
    # An ensemble joined again is taken apart: three members, each once.
    abc = join_refiners([ab, c])
    assert abc.config.members == 3
    want3 = sum(r(x).log_softmax(1) for r in (a, b, c)) / 3
    assert torch.allclose(abc(x), want3, atol=1e-5)
    # Through a checkpoint (the config's members rebuild the shape).
    net_cfg = dataclasses.replace(get_preset("tiny"), refiner=abc.config)
    net = EPRecon(net_cfg).eval()
    net.refiner = abc
    path = save_checkpoint(tmp_path / "ens.safetensors", net, net_cfg)
    loaded = load_checkpoint(path)[0].refiner.eval()
    assert torch.allclose(loaded(x), abc(x), atol=1e-6)
    assert loaded.classes(x).shape == (6,)


def test_join_refiners_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        join_refiners([])
    with pytest.raises(ValueError, match="one shape"):
        join_refiners([SceneRefiner(RefinerConfig(hidden=8)),
                       SceneRefiner(RefinerConfig(hidden=16))])
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match="members"):
            RefinerConfig(members=bad)
    with pytest.raises(ValueError, match="single refiner"):
        SceneRefiner(RefinerConfig(hidden=8, members=2)).set_normalisation(
            torch.randn(4, RefinerConfig().num_features))


def test_classes_equal_the_forward_pass_for_a_single_refiner_and_an_ensemble():
    from eprecon.model.refiner import join_refiners

    torch.manual_seed(1)
    cfg = RefinerConfig(hidden=12)
    nets = [SceneRefiner(cfg) for _ in range(3)]
    for n in nets:
        with torch.no_grad():
            n.feature_mean.normal_()
            n.feature_std.uniform_(0.5, 2.0)
    ensemble = join_refiners(nets)
    x = torch.randn(9000, cfg.num_features) * 3  # more than one batch of 4096
    ids = torch.tensor(SCANNET20_IDS)
    for r in (nets[0].eval(), ensemble.eval()):
        want = ids[r(x).argmax(1)]
        assert torch.equal(r.classes(x, dtype=torch.float32), want)
        assert r.classes(x[:0]).shape == (0,)
        # In bf16 (the default where the CPU has it) only near ties may change.
        fast = r.classes(x, dtype=torch.bfloat16)
        assert fast.shape == want.shape and float((fast == want).float().mean()) > 0.97
    with pytest.raises(ValueError, match="features must be"):
        ensemble.classes(x[:, :5])
    # Dropout plays no part, whatever the mode.
    assert torch.equal(ensemble.train().classes(x), ensemble.eval().classes(x))


def test_classes_default_to_bf16_only_where_the_cpu_has_it(monkeypatch):
    import eprecon.machine as machine
    import eprecon.model.refiner as refiner_module

    torch.manual_seed(2)
    net = SceneRefiner(RefinerConfig(hidden=8)).eval()
    x = torch.randn(50, net.config.num_features)
    for native, dtype in ((False, torch.float32), (True, torch.bfloat16)):
        monkeypatch.setattr(refiner_module, "native_bf16", lambda native=native: native)
        assert torch.equal(net.classes(x), net.classes(x, dtype=dtype))
    for extensions, native in ((("avx2", "fma"), False), (("avx512f", "avx512_bf16"), True),
                               (("amx_bf16",), True)):
        machine.native_bf16.cache_clear()
        monkeypatch.setattr(machine, "cpu_info",
                            lambda e=extensions: machine.CpuInfo("cpu", e, 2))
        assert machine.native_bf16() is native
    machine.native_bf16.cache_clear()


def test_classes_are_the_same_through_onednn_and_through_the_blas(monkeypatch):
    import eprecon.model.refiner as refiner_module

    torch.manual_seed(2)
    net = join_refiners([SceneRefiner(RefinerConfig(hidden=16)) for _ in range(3)]).eval()
    x = torch.randn(3000, net.config.num_features) * 3
    got = net.classes(x, dtype=torch.float32)
    got_bf16 = net.classes(x, dtype=torch.bfloat16)
    monkeypatch.setattr(refiner_module, "onednn_linear_op", lambda: None)
    assert torch.equal(net.classes(x, dtype=torch.float32), got)
    # bf16 products in another library round differently: near ties only.
    assert float((net.classes(x, dtype=torch.bfloat16) == got_bf16).float().mean()) > 0.99
    y = torch.randn(7, 5)
    w, b = torch.randn(4, 5), torch.randn(4)
    assert torch.allclose(refiner_module._linear(y, w, b, relu=True),
                          (y @ w.T + b).clamp(min=0))


def test_classes_multiply_whole_blocks_of_rows_whatever_the_voxel_count():
    # oneDNN keeps compiled code for every shape its products see: voxel counts that
    # change with every fragment must not reach the products as new shapes.
    import eprecon.model.refiner as refiner_module

    rows: set[int] = set()
    linear = refiner_module._linear

    def recording(x, *args, **kwargs):
        rows.add(int(x.shape[0]))
        return linear(x, *args, **kwargs)

    torch.manual_seed(3)
    net = SceneRefiner(RefinerConfig(hidden=8)).eval()
    x = torch.randn(5000, net.config.num_features)
    ids = torch.tensor(SCANNET20_IDS)
    for dtype in (torch.float32, torch.bfloat16):
        rows.clear()
        for n in (1, 37, 511, 513, 4096, 5000):
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(refiner_module, "_linear", recording)
                got = net.classes(x[:n], dtype=dtype)
            assert got.shape == (n,)
            # Each voxel's class is its own: the padding rows change none.
            alone = torch.cat([net.classes(x[i:i + 1], dtype=dtype) for i in range(0, n, 97)])
            assert torch.equal(got[::97], alone)
            if dtype == torch.float32:
                assert torch.equal(got, ids[net(x[:n]).argmax(1)])
        assert rows == {512, 1024, 4096}, rows
