"""The CSV logs of a training run (`train.csv`, `val.csv`): one row per log step, a header
first, resumable (rows past a resumed step are dropped, then written again)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

__all__ = ["CsvLog", "read_series"]


class CsvLog:
    """A CSV log whose columns are those of its first row (kept across resumes: a later
    row's other keys are left out); floats are written to 6 significant digits.

    Rows without an integer `step` are dropped on `load`."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.columns: list[str] | None = None
        self.rows: list[dict[str, str]] = []

    def load(self, upto_step: int | None) -> None:
        """Keep the rows of an existing log with step <= `upto_step` (the file is
        rewritten with them); None: start empty (the file is removed)."""
        self.rows, self.columns = [], None
        if upto_step is None:
            self.path.unlink(missing_ok=True)
            return
        if not self.path.is_file():
            return
        with open(self.path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            self.columns = list(reader.fieldnames or []) or None
            for row in reader:
                try:
                    if int(row.get("step") or "") <= upto_step:
                        self.rows.append(row)
                except ValueError:
                    continue
        self._rewrite()

    def _rewrite(self) -> None:
        if self.columns is None:
            return
        buf = io.StringIO()
        w = csv.DictWriter(buf, self.columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(self.rows)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        tmp.write_text(buf.getvalue(), encoding="utf-8")
        tmp.replace(self.path)

    def append(self, row: dict[str, Any]) -> None:
        """Append one row (the header first when the log has no columns yet)."""
        text = {k: (f"{v:.6g}" if isinstance(v, float) else str(v)) for k, v in row.items()}
        if self.columns is None:
            self.columns = list(row)
            self.rows = []
            self._rewrite()
        self.rows.append(text)
        with open(self.path, "a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, self.columns, extrasaction="ignore").writerow(text)

    def series(self, column: str) -> tuple[list[float], list[float]]:
        """(steps, values) of a column, skipping cells that are not numbers."""
        xs, ys = [], []
        for r in self.rows:
            try:
                x, y = float(r["step"]), float(r[column])
            except (KeyError, TypeError, ValueError):
                continue
            xs.append(x)
            ys.append(y)
        return xs, ys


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
