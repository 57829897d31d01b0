"""The curves PNG of a training run (`curves.png`): line charts drawn with matplotlib."""

from __future__ import annotations

import io
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from eprecon.data.groundtruth.store import atomic_write_bytes

log = logging.getLogger(__name__)

__all__ = ["ema", "plot_curves", "write_curves"]

# (name, xs, ys) of one line.
Series = tuple[str, Sequence[float], Sequence[float]]


def plot_curves(path: str | Path, series: Sequence[Series], title: str = "",
                x_label: str = "step", log_y: bool = True,
                size: tuple[int, int] = (960, 540)) -> Path:
    """A line chart PNG with axes, a grid and a legend, written atomically.

    Args:
        series: (name, xs, ys) per line; non-finite values (and, with `log_y`,
            non-positive ones) are left out, and so are lines left with no point. A line
            of one point is drawn as a marker.
        size: (width, height) pixels.
    Returns:
        The path written (an empty chart when no line has a point).
    """
    # matplotlib is imported where a chart is drawn: the trainer imports this module
    # at its top for `ema`. The object API on the Agg canvas: no pyplot, so no global
    # backend is chosen or changed for the process that trains.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    dpi = 100
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    drawn = 0
    for name, xs, ys in series:
        x = np.asarray(xs, np.float64)
        y = np.asarray(ys, np.float64)
        if x.size == 0 or x.shape != y.shape:
            continue
        ok = np.isfinite(x) & np.isfinite(y) & ((y > 0) if log_y else True)
        if not ok.any():
            continue
        style = "o" if int(ok.sum()) == 1 else "-"
        ax.plot(x[ok], y[ok], style, label=name, linewidth=1.2, markersize=4)
        drawn += 1
    if log_y and drawn:
        ax.set_yscale("log")
    ax.set_xlabel(x_label)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title, fontsize=11)
    ax.grid(True, which="both", color="0.92")
    if drawn:
        # Beside the axes: a legend inside would hide lines of a chart with many.
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
                  borderaxespad=0.0)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    path = Path(path)
    data = buf.getvalue()
    atomic_write_bytes(path, lambda f: f.write(data))
    return path


def write_curves(path: Path, series: Sequence[Series], title: str) -> Path | None:
    """The curves PNG (`plot_curves`), or None when there is nothing to plot or it cannot
    be written (logged: a plot never stops a run)."""
    if not series:
        return None
    try:
        return plot_curves(path, series, title)
    except OSError as err:
        log.warning("%s", err)
        return None


def ema(ys: Sequence[float], alpha: float = 0.1) -> list[float]:
    """The exponential moving average of `ys` (non-finite values skipped; NaN until the
    first finite one)."""
    out: list[float] = []
    m = None
    for y in ys:
        if math.isfinite(y):
            m = y if m is None else (1 - alpha) * m + alpha * y
        out.append(m if m is not None else float("nan"))
    return out
