"""The generator's real-camera looks (`Photometric`): off by default, deterministic, only
the colour images change, and each effect's known answer."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from eprecon.data.synthetic import PRESETS, generate_scene, load_scene
from eprecon.data.synthetic.render import Photometric, RenderConfig, jpeg, motion_blur

SMALL = replace(PRESETS["tiny"], width=160, height=120, video=False)
PHOTO = replace(SMALL, render=RenderConfig(photometric=Photometric()))


def _frames(scene, kind: str, ext: str):
    flag = cv2.IMREAD_UNCHANGED
    return [cv2.imread(str(p), flag) for p in sorted((scene / kind).glob(f"*.{ext}"))]


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    plain = generate_scene(tmp_path_factory.mktemp("plain"), 3, frames=4, seed=11,
                           preset=SMALL)
    photo = generate_scene(tmp_path_factory.mktemp("photo"), 3, frames=4, seed=11,
                           preset=PHOTO)
    return plain, photo


def test_only_the_colour_images_change(pair):
    plain, photo = pair
    for kind, ext in (("depth", "png"), ("label", "png"), ("instance", "png")):
        for a, b in zip(_frames(plain, kind, ext), _frames(photo, kind, ext)):
            np.testing.assert_array_equal(a, b)
    diffs = [np.abs(a.astype(int) - b.astype(int)).mean()
             for a, b in zip(_frames(plain, "color", "jpg"), _frames(photo, "color", "jpg"))]
    assert all(d > 1.0 for d in diffs)
    extras = load_scene(photo).extras
    assert {"white_balance", "gamma", "specular"} <= set(extras)
    assert 1.8 <= extras["gamma"] <= 2.6
    assert "gamma" not in load_scene(plain).extras  # the plain preset draws nothing new


def test_same_seed_same_images(pair, tmp_path):
    _, photo = pair
    again = generate_scene(tmp_path, 3, frames=4, seed=11, preset=PHOTO)
    for a, b in zip(_frames(photo, "color", "jpg"), _frames(again, "color", "jpg")):
        np.testing.assert_array_equal(a, b)


def test_motion_blur_spreads_an_impulse_along_its_direction():
    img = np.zeros((21, 21, 3), np.float32)
    img[10, 10] = 1.0
    assert motion_blur(img, 0.5, 0.0) is img  # under a pixel: unchanged
    out = motion_blur(img, 7.0, 0.0)  # horizontal
    assert out.sum() == pytest.approx(3.0, rel=1e-5)  # energy kept
    assert (out[10, 7:14, 0] > 0).all() and out[:10].sum() == 0 and out[11:].sum() == 0
    vertical = motion_blur(img, 7.0, np.pi / 2)
    assert (vertical[7:14, 10, 0] > 0).all() and vertical[:, :10].sum() == 0


def test_jpeg_round_trip():
    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3)).astype(np.uint8), (0, 0), 3)
    good = jpeg(smooth, 95)
    bad = jpeg(smooth, 10)
    assert good.shape == smooth.shape and good.dtype == np.uint8
    err_good = np.abs(good.astype(int) - smooth).mean()
    err_bad = np.abs(bad.astype(int) - smooth).mean()
    assert err_good < 2.0 and err_bad > err_good


def test_photometric_ranges_are_checked():
    with pytest.raises(ValueError, match="Photometric"):
        Photometric(gamma=(2.6, 1.8))
    with pytest.raises(ValueError, match="Photometric"):
        Photometric(jpeg_quality=(0, 90))
    assert PRESETS["train"].render.photometric is None
    assert PRESETS["train_photo"].render.photometric == Photometric()


def test_kitchen_counters_get_upper_cabinets():
    from eprecon.data.synthetic.layout import LayoutConfig, build_scene
    from eprecon.data.synthetic.objects import CABINET, COUNTER

    cfg = LayoutConfig(objects=(8, 25), wall_cabinet_prob=1.0)
    found = 0
    for s in range(60):
        rng = np.random.default_rng(np.random.SeedSequence(s, spawn_key=(s,)))
        scene = build_scene(rng, cfg)
        tops = {}
        for p in scene.parts:
            if p.label == COUNTER:
                z = p.z_range[1]
                if p.instance not in tops or z > tops[p.instance].z_range[1]:
                    tops[p.instance] = p
        uppers = [p for p in scene.parts if p.label == CABINET and p.z_range[0] > 1.2]
        for top in tops.values():
            for up in uppers:
                gap = up.z_range[0] - top.z_range[1]
                # Over the counter: 45-60 cm above its top, as wide, the same heading.
                if (0.44 <= gap <= 0.61 and abs(up.size[0] - top.size[0]) < 1e-6
                        and abs(np.cos(up.yaw - top.yaw) - 1) < 1e-6):
                    found += 1
        if found >= 2:
            break
    assert found >= 2
    # The presets without it draw nothing for it.
    assert PRESETS["train"].layout.wall_cabinet_prob == 0.0
    assert PRESETS["train_photo"].layout.wall_cabinet_prob > 0
