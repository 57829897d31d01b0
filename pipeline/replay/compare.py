"""Comparing recorded tensors with re-run or other recorded ones: tolerances, per-tensor
and per-row differences, and the report's table.

Metrics per tensor: max-abs error and relative error (max-abs over the recorded tensor's
largest magnitude); per row: voxel-set IoU of the coordinate / key tensors, label
agreement (semantic and instance ids on the voxels both sides hold), and for fusion the
mesh's Chamfer distance (symmetric mean nearest-vertex distance, metres).

Pass / fail. A float tensor passes when its shape and dtype match and max-abs <= atol +
rtol * (largest recorded magnitude); integer and bool tensors (coordinates, labels,
counts) must be equal: a tolerance on floats does not excuse a voxel that flipped. The
mesh passes when its faces are equal and its vertices are within the same float
tolerance. The default tolerance is 0: bit-identical.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

BF16_SUFFIX = ".bf16"  # as pipeline.stages.model stores bfloat16 tensors


@dataclass(frozen=True)
class Tolerance:
    """How far a float tensor may be from the recorded one: max-abs <= atol + rtol *
    (largest recorded magnitude). Integer and bool tensors must be equal."""

    atol: float = 0.0
    rtol: float = 0.0

    def allows(self, max_abs: float, scale: float) -> bool:
        return max_abs <= self.atol + self.rtol * scale


# The default tolerance: bit-identical.
EXACT = Tolerance()


@dataclass(frozen=True)
class TensorDiff:
    """One tensor compared: `a` is the reference (the recording), `b` the other.

    Attributes:
        max_abs: largest absolute difference (inf when the shapes or dtypes differ or
            the tensor is missing on one side).
        max_rel: max_abs over the reference's largest magnitude.
        ok: within the tolerance (exactly equal for integer / bool tensors).
        note: why not, in words ("" when ok).
    """

    name: str
    dtype: str
    shape_a: tuple[int, ...] | None
    shape_b: tuple[int, ...] | None
    max_abs: float
    max_rel: float
    ok: bool
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype,
                "shape_a": None if self.shape_a is None else list(self.shape_a),
                "shape_b": None if self.shape_b is None else list(self.shape_b),
                "max_abs": _json_float(self.max_abs), "max_rel": _json_float(self.max_rel),
                "ok": self.ok, "note": self.note}


@dataclass
class RowDiff:
    """One stage and fragment (or the frames of a frame-kind stage, or a topic) compared.

    Attributes:
        stage: the stage (or "topic /camera/image" for a Foxglove topic in a diff).
        where: "0", "1", ... (fragment), "frames" (all frames of a frame-kind stage),
            "final" (fusion's end-of-stream mesh) or "messages" (a topic).
        fragment: the fragment index, or None.
        tensors: every tensor compared (for frame rows: the worst frame per name).
        voxel_iou: smallest IoU of the coordinate / key sets (None: none compared).
        label_agreement: smallest fraction of equal semantic / instance ids over the
            voxels both sides hold (None: no labels).
        chamfer_m: the mesh's symmetric Chamfer distance, metres (fusion rows).
        ms: time the replay spent re-running it (None in a diff).
        error: the exception the stage raised on the recorded input, or why the row
            could not be compared; such a row fails.
        note: anything worth knowing (frames that differ, skipped parts).
    """

    stage: str
    where: str
    fragment: int | None = None
    tensors: list[TensorDiff] = field(default_factory=list)
    voxel_iou: float | None = None
    label_agreement: float | None = None
    chamfer_m: float | None = None
    ms: float | None = None
    error: str = ""
    note: str = ""
    skipped: bool = False
    items: int | None = None  # what the "tensors" column counts instead (topic messages)

    @property
    def ok(self) -> bool:
        return self.skipped or (not self.error and all(t.ok for t in self.tensors))

    @property
    def first_bad(self) -> TensorDiff | None:
        return next((t for t in self.tensors if not t.ok), None)

    @property
    def max_abs(self) -> float:
        return max((t.max_abs for t in self.tensors), default=0.0)

    @property
    def max_rel(self) -> float:
        return max((t.max_rel for t in self.tensors), default=0.0)

    def why(self) -> str:
        """One line: what differs first."""
        if self.error:
            return self.error
        bad = self.first_bad
        if bad is None:
            return "ok"
        return f"tensor {bad.name!r}: {bad.note}"

    def as_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "where": self.where, "fragment": self.fragment,
                "ok": self.ok, "skipped": self.skipped, "max_abs": _json_float(self.max_abs),
                "max_rel": _json_float(self.max_rel),
                "voxel_iou": _json_float(self.voxel_iou),
                "label_agreement": _json_float(self.label_agreement),
                "chamfer_m": _json_float(self.chamfer_m),
                "ms": None if self.ms is None else round(self.ms, 3),
                "error": self.error, "note": self.note,
                "tensors": [t.as_dict() for t in self.tensors]}


@dataclass
class Report:
    """A replay or a diff: its rows in dataflow order, and what it ran with.

    Attributes:
        kind: "replay" or "diff".
        a, b: the recording (replay: b is the checkpoint) / the two recordings.
        settings: checkpoint, threads, bf16, tolerance, ... as JSON-able values.
        rows: every row, stage by stage in dataflow order, fragments in order.
        notes: things worth knowing about the whole run (skipped stages, ...).
    """

    kind: str
    a: str
    b: str
    settings: dict[str, Any]
    rows: list[RowDiff]
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(r.ok for r in self.rows)

    @property
    def first_failure(self) -> RowDiff | None:
        return next((r for r in self.rows if not r.ok), None)

    def verdict(self) -> str:
        """One line: all within tolerance, or the first stage and fragment that differ."""
        bad = self.first_failure
        compared = sum(1 for r in self.rows if not r.skipped)
        if bad is None:
            what = "within tolerance" if self.kind == "replay" else "equal"
            return f"{self.kind}: all {compared} rows {what}"
        where = f"fragment {bad.where}" if bad.fragment is not None else bad.where
        failed = sum(1 for r in self.rows if not r.ok)
        return (f"{self.kind}: {failed} of {compared} rows differ; first: stage "
                f"'{bad.stage}' {where}: {bad.why()}")

    def as_dict(self) -> dict[str, Any]:
        bad = self.first_failure
        return {"kind": self.kind, "a": self.a, "b": self.b, "passed": self.passed,
                "verdict": self.verdict(),
                "first_failure": None if bad is None else
                {"stage": bad.stage, "where": bad.where, "fragment": bad.fragment,
                 "why": bad.why()},
                "settings": self.settings, "notes": self.notes,
                "rows": [r.as_dict() for r in self.rows]}

    def write(self, path: str | Path) -> Path:
        """The report as JSON (atomically)."""
        path = Path(path)
        _write_atomic(path, json.dumps(self.as_dict(), indent=1) + "\n")
        return path

    def table(self) -> str:
        """One line per row: stage, fragment, tensors, how many differ, max-abs, max-rel,
        voxel IoU, label agreement, Chamfer (m), ms, status."""
        head = ("stage", "fragment", "tensors", "differ", "max_abs", "max_rel", "voxel_iou",
                "labels", "chamfer_m", "ms", "status")
        lines = [head]
        for r in self.rows:
            status = "skipped" if r.skipped else ("ok" if r.ok else "DIFFERS")
            if r.error.startswith("raised") and not r.skipped:
                status = "ERROR"  # the current code failed on the recorded input
            lines.append((r.stage, r.where, str(len(r.tensors) if r.items is None else r.items),
                          str(sum(1 for t in r.tensors if not t.ok)),
                          _fmt(r.max_abs if r.tensors else None),
                          _fmt(r.max_rel if r.tensors else None), _fmt(r.voxel_iou, ".4f"),
                          _fmt(r.label_agreement, ".4f"), _fmt(r.chamfer_m),
                          _fmt(r.ms, ".1f"), status))
        widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
        text = ["  ".join(c.ljust(w) if i < 2 or i == len(head) - 1 else c.rjust(w)
                          for i, (c, w) in enumerate(zip(line, widths))).rstrip()
                for line in lines]
        return "\n".join(text)


def _fmt(v: float | None, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return format(v, spec)


def _json_float(v: float | None) -> float | str | None:
    if v is None:
        return None
    if math.isinf(v) or math.isnan(v):
        return str(v)
    return float(v)


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def _as_compared(name: str, a: np.ndarray) -> np.ndarray:
    """A bfloat16 tensor (int16 bits under `name.bf16`) as float32, else as is."""
    if name.endswith(BF16_SUFFIX) and a.dtype == np.int16:
        return torch.from_numpy(np.ascontiguousarray(a)).view(torch.bfloat16).float().numpy()
    return a


def compare_arrays(name: str, a: np.ndarray | None, b: np.ndarray | None,
                   tol: Tolerance) -> TensorDiff:
    """Compare `b` with the reference `a` (see the module docstring for the rule)."""
    if a is None or b is None:
        side = "the recording" if a is None else "the re-run"
        present = a if a is not None else b
        return TensorDiff(name, str(present.dtype), None if a is None else a.shape,
                          None if b is None else b.shape, math.inf, math.inf, False,
                          f"missing in {side}")
    if a.dtype != b.dtype or a.shape != b.shape:
        return TensorDiff(name, str(a.dtype), a.shape, b.shape, math.inf, math.inf, False,
                          f"{b.dtype} {list(b.shape)} instead of {a.dtype} {list(a.shape)}")
    fa, fb = _as_compared(name, a), _as_compared(name, b)
    if fa.size == 0:
        return TensorDiff(name, str(a.dtype), a.shape, b.shape, 0.0, 0.0, True)
    if fa.dtype.kind in "fc":
        xa, xb = fa.astype(np.complex128 if fa.dtype.kind == "c" else np.float64), \
            fb.astype(np.complex128 if fb.dtype.kind == "c" else np.float64)
        nan_a, nan_b = np.isnan(xa), np.isnan(xb)
        if not np.array_equal(nan_a, nan_b):
            return TensorDiff(name, str(a.dtype), a.shape, b.shape, math.inf, math.inf,
                              False, "NaN in different places")
        same = (xa == xb) | nan_a  # equal infinities count as equal
        with np.errstate(invalid="ignore"):  # inf - inf where `same` masks it anyway
            d = np.where(same, 0.0, np.abs(xa - xb))
        max_abs = float(d.max())
        finite = np.isfinite(xa) & ~nan_a
        scale = float(np.abs(xa[finite]).max()) if finite.any() else 0.0
        max_rel = max_abs / scale if scale > 0 else (0.0 if max_abs == 0 else math.inf)
        ok = tol.allows(max_abs, scale) and math.isfinite(max_abs)
        note = "" if ok else (f"max abs {max_abs:.3g} (rel {max_rel:.3g}) over the "
                              f"tolerance {tol.atol:g} + {tol.rtol:g} * {scale:.3g}")
        return TensorDiff(name, str(a.dtype), a.shape, b.shape, max_abs, max_rel, ok, note)
    if np.array_equal(fa, fb):
        return TensorDiff(name, str(a.dtype), a.shape, b.shape, 0.0, 0.0, True)
    ia, ib = fa.astype(np.int64), fb.astype(np.int64)
    max_abs = float(np.abs(ia - ib).max())
    scale = float(np.abs(ia).max())
    max_rel = max_abs / scale if scale > 0 else math.inf
    n = int((ia != ib).sum())
    return TensorDiff(name, str(a.dtype), a.shape, b.shape, max_abs, max_rel, False,
                      f"{n} of {ia.size} values differ (integers must be equal)")


def _row_keys(a: np.ndarray) -> np.ndarray:
    """Rows of an (N, k) integer array (or items of an (N,) one) as sortable keys."""
    a = np.ascontiguousarray(a)
    if a.ndim == 1:
        return a
    return a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).reshape(-1)


def set_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of the row sets of two (N, 3) coordinate arrays (or two key vectors)."""
    ua, ub = np.unique(_row_keys(a)), np.unique(_row_keys(b))
    inter = np.intersect1d(ua, ub, assume_unique=True).size
    union = ua.size + ub.size - inter
    return 1.0 if union == 0 else inter / union


def _is_coords(name: str, a: np.ndarray) -> bool:
    base = name.rsplit("/", 1)[-1]
    return a.dtype.kind in "iu" and ((base.endswith("coords") and a.ndim == 2
                                      and a.shape[1] == 3)
                                     or (base.endswith("_keys") and a.ndim == 1))


def voxel_iou(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float | None:
    """The smallest IoU over the coordinate / key tensors both sides hold."""
    ious = [set_iou(a[n], b[n]) for n in a
            if n in b and _is_coords(n, a[n]) and _is_coords(n, b[n])]
    return min(ious) if ious else None


def label_agreement(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float | None:
    """The smallest fraction of equal labels over the voxels both sides hold: for each
    `<p>/semantic` and `<p>/instance` with a `<p>/coords` beside it."""
    out = []
    for name in a:
        prefix, _, base = name.rpartition("/")
        if base not in ("semantic", "instance") or name not in b:
            continue
        coords = f"{prefix}/coords" if prefix else "coords"
        if coords not in a or coords not in b:
            continue
        ka, kb = _row_keys(a[coords]), _row_keys(b[coords])
        if len(ka) != len(a[name]) or len(kb) != len(b[name]):
            continue
        _, ia, ib = np.intersect1d(ka, kb, assume_unique=False, return_indices=True)
        if ia.size == 0:
            out.append(1.0 if len(ka) == len(kb) == 0 else 0.0)
            continue
        out.append(float((a[name][ia] == b[name][ib]).mean()))
    return min(out) if out else None


@dataclass(frozen=True, eq=False)
class MeshData:
    """A mesh as the MCAP holds it: (V, 3) float64 vertices, (F, 3) int64 faces."""

    vertices: np.ndarray
    faces: np.ndarray


def chamfer_m(a: MeshData, b: MeshData) -> float:
    """Symmetric Chamfer distance between the two vertex sets: the mean of both
    directions' mean nearest-vertex distance, metres (0 when equal; inf when exactly one
    is empty)."""
    va, vb = a.vertices, b.vertices
    if len(va) == 0 or len(vb) == 0:
        return 0.0 if len(va) == len(vb) else math.inf
    if va.shape == vb.shape and np.array_equal(va, vb):
        return 0.0
    # scipy only for the Chamfer distance of two meshes that differ: `eprecon diff` imports
    # this module without it.
    from scipy.spatial import cKDTree

    dab = cKDTree(vb).query(va)[0]
    dba = cKDTree(va).query(vb)[0]
    return float(0.5 * (dab.mean() + dba.mean()))


def compare_mesh(a: MeshData | None, b: MeshData | None, tol: Tolerance
                 ) -> tuple[list[TensorDiff], float | None]:
    """The mesh's vertices and faces as tensors, and its Chamfer distance."""
    if a is None and b is None:
        return [], None
    if a is None or b is None:
        diffs = [compare_arrays("mesh/vertices", None if a is None else a.vertices,
                                None if b is None else b.vertices, tol)]
        return diffs, math.inf
    diffs = [compare_arrays("mesh/vertices", a.vertices, b.vertices, tol),
             compare_arrays("mesh/faces", a.faces, b.faces, tol)]
    return diffs, chamfer_m(a, b)


def compare_row(stage: str, where: str, fragment: int | None, a: dict[str, np.ndarray],
                b: dict[str, np.ndarray], tol: Tolerance, *, skip: Sequence[str] = ()
                ) -> RowDiff:
    """Every tensor of `a` (the reference) against `b`, plus the row's IoU and labels.

    Args:
        skip: name prefixes left out (e.g. a stage's recorded inputs).
    """
    names = [n for n in dict.fromkeys([*a, *b]) if not any(n.startswith(s) for s in skip)]
    diffs = [compare_arrays(n, a.get(n), b.get(n), tol) for n in names]
    return RowDiff(stage, where, fragment, diffs, voxel_iou(a, b), label_agreement(a, b))


def frame_row(stage: str, pairs: Iterator[tuple[int, dict, dict | None, float, str]],
               tol: Tolerance) -> RowDiff:
    """One row for a frame-kind stage: per tensor name the worst frame; `pairs` yields
    (frame, recorded tensors, re-run tensors or None, ms, error)."""
    worst: dict[str, TensorDiff] = {}
    frames = differing = 0
    first_bad: int | None = None
    ms = 0.0
    error = ""
    for index, ref, got, call_ms, err in pairs:
        frames += 1
        ms += call_ms
        if err or got is None:
            error = error or f"frame {index}: {err or 'no output'}"
            differing += 1
            first_bad = index if first_bad is None else first_bad
            continue
        row = compare_row(stage, str(index), None, ref, got, tol)
        if not row.ok:
            differing += 1
            first_bad = index if first_bad is None else first_bad
        for t in row.tensors:
            old = worst.get(t.name)
            if old is None or (old.ok and not t.ok) or (old.ok == t.ok and
                                                       t.max_abs > old.max_abs):
                worst[t.name] = t
    note = f"{frames} frames, {differing} differ" + (
        f" (first: frame {first_bad})" if first_bad is not None else "")
    return RowDiff(stage, "frames", None, list(worst.values()), ms=ms, error=error,
                   note=note)
