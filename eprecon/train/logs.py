"""The CSV logs of a training run (`train.csv`, `val.csv`): one row per log step, a header
first, resumable (rows past a resumed step are dropped, then written again)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

__all__ = ["append_row", "read_columns", "read_series", "truncate_after_step"]


def append_row(path: Path, row: dict[str, float | int]) -> None:
    """Append one row (the header too when the file is new); floats to 6 significant
    digits."""
    new = not path.exists()
    with open(path, "a", encoding="utf-8") as f:
        if new:
            f.write(",".join(row) + "\n")
        f.write(",".join(f"{v:.6g}" if isinstance(v, float) else str(v)
                         for v in row.values()) + "\n")


def truncate_after_step(path: Path, upto_step: int) -> None:
    """Drop rows past the resumed step (written after the last checkpoint); rows whose
    first column is not a step go too."""
    if not path.exists():
        return
    lines = path.read_text(encoding="utf-8").splitlines()
    keep = lines[:1]
    for ln in lines[1:]:
        try:
            if int(ln.split(",", 1)[0]) <= upto_step:
                keep.append(ln)
        except ValueError:
            continue
    path.write_text("\n".join(keep) + "\n", encoding="utf-8")


def read_columns(path: Path) -> dict[str, list[float]]:
    """The numeric columns of a log (rows that do not parse are skipped)."""
    if not path.is_file():
        return {}
    out: dict[str, list[float]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            try:
                values = {k: float(v) for k, v in row.items() if k}
            except (TypeError, ValueError):
                continue
            for k, v in values.items():
                out.setdefault(k, []).append(v)
    return out


def read_series(path: Path) -> dict[str, tuple[list[int], list[float]]]:
    """Per column of a training CSV, its (steps, values), skipping cells that are empty or
    not finite numbers (a metric a validation could not compute). Rows without an integer
    `step` are skipped; a missing file gives {}."""
    out: dict[str, tuple[list[int], list[float]]] = {}
    if not path.is_file():
        return out
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            try:
                step = int(float(row.get("step") or ""))
            except (ValueError, OverflowError):
                continue
            for key, cell in row.items():
                if not key or key == "step" or cell is None:
                    continue
                try:
                    value = float(cell)
                except ValueError:
                    continue
                if math.isfinite(value):
                    steps, values = out.setdefault(key, ([], []))
                    steps.append(step)
                    values.append(value)
    return out
