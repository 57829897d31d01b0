"""`benchmarks/labelled_views.py`: the class-coloured rendering and its legend on a
hand-made mesh."""

from __future__ import annotations

import numpy as np

from pipeline.record.rerun_sink import label_colors
from tests.benchmarks import load_benchmark
from tests.benchmarks.test_real_sequence import _floor_and_wall


def _script():
    return load_benchmark("labelled_views")


def test_render_labels_colours_what_it_hits_by_class():
    views = _script()
    mesh = _floor_and_wall()  # floor z = 0 (label 2), wall x = 2 (label 1)
    from eprecon.geometry.camera import look_at

    k = np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])
    # From (0.3, 1, 1) looking down at the wall's foot: wall above, floor below.
    img = views.render_labels(mesh, k, look_at([0.3, 1.0, 1.0], [2.0, 1.0, 0.3]).numpy(),
                              (64, 48))
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    wall, floor = label_colors(np.array([1]))[0], label_colors(np.array([2]))[0]

    def hue(px):  # shading scales the colour: compare directions
        px = np.asarray(px, float)
        return px / max(np.linalg.norm(px), 1e-9)

    assert np.allclose(hue(img[2, 32]), hue(wall), atol=0.02)
    assert np.allclose(hue(img[46, 32]), hue(floor), atol=0.02)
    # Looking away from both: nothing hit, all white.
    away = views.render_labels(mesh, k, look_at([1.0, 1.0, 1.0], [0.0, 1.0, 1.5]).numpy(),
                               (64, 48))
    assert (away == 255).all()


def test_legend_names_the_classes_present():
    views = _script()
    strip = views.legend(np.array([1] * 90 + [2] * 9 + [5]), 400)
    # Two classes above 1 % (the chair at exactly 1 % is left out): one row.
    assert strip.shape == (32, 400, 3)
    assert (strip != 255).any()
