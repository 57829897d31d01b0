"""The curves PNG: a matplotlib chart written atomically, or skipped with a warning."""

from __future__ import annotations

import math

import cv2

from eprecon.train.curves import ema, plot_curves, write_curves


def test_plot_curves_draws_a_png(tmp_path):
    xs = list(range(1, 51))
    path = plot_curves(tmp_path / "c.png", [
        ("train", xs, [math.exp(-x / 10) + 0.1 for x in xs]),
        ("with zeros", xs, [0.0] * 10 + [0.5] * 40),
        ("val", [10, 20], [0.5, float("nan")]),
        ("empty", [], [])], title="t")
    img = cv2.imread(str(path))
    assert img.shape == (540, 960, 3) and (img < 250).any()
    assert list(tmp_path.iterdir()) == [path]
    # Lines are drawn in colour (axes and text are grey levels).
    b, g, r = (img[..., c].astype(int) for c in range(3))
    assert ((abs(b - g) > 60) | (abs(g - r) > 60)).sum() > 200
    empty = plot_curves(tmp_path / "empty.png", [])  # no data: still a valid (empty) chart
    assert cv2.imread(str(empty)).shape == (540, 960, 3)


def test_curves_written_or_skipped(tmp_path):
    assert write_curves(tmp_path / "none.png", [], "t") is None
    out = write_curves(tmp_path / "c.png", [("loss", [1, 2, 3], [1.0, 0.5, 0.25])], "t")
    assert out is not None and cv2.imread(str(out)) is not None
    # A path that cannot be written (a file stands where its folder should) is logged,
    # not raised.
    (tmp_path / "blocker").write_text("x")
    assert write_curves(tmp_path / "blocker" / "c.png", [("loss", [1, 2], [1.0, 0.5])],
                        "t") is None


def test_ema_known_answer():
    assert ema([1.0, float("nan"), 3.0], alpha=0.5) == [1.0, 1.0, 2.0]
    got = ema([float("inf"), 2.0], alpha=0.5)
    assert math.isnan(got[0]) and got[1] == 2.0
