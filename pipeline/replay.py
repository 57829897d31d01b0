"""`eprecon replay` and `eprecon diff`: recordings as regression tests.

    report = replay(ReplayConfig("out/demo/recording.mcap"))   # re-run, compare
    report = diff_recordings("a.mcap", "b.mcap")               # two recordings
    result = diff_rrd("a.rrd", "b.rrd")                        # through `rerun rrd compare`

Replay. Every recorded stage is re-run on its *recorded* inputs, one fragment at a time,
with the current code and the given weights, and its outputs are compared with the
recorded ones. Each stage is isolated (it reads what the recording says its input was,
not what the replay of the stage before made), so the first stage that differs is where
a change took effect:

    pose         the capture topic -> the pose topic (a dataset's own poses only: a pose
                 file or SfM is not in the recording)
    keyframes    the pose topic, frame by frame -> each fragment's keyframe window
    depth_prior  the keyframe window -> backbone features, prior voxels and logits
    recon        the depth prior's tensors + the GRU state the fragment read
                 (`state_in/*`) -> every level
    panoptic     the depth prior's and the reconstruction's tensors -> fine level, labels
    fusion       the panoptic outputs in fragment order (the scene is rebuilt as it went)
                 -> the scene delta, the instance table and the mesh on `/scene/mesh`

Metrics per tensor: max-abs error and relative error (max-abs over the recorded tensor's
largest magnitude); per row: voxel-set IoU of the coordinate / key tensors, label
agreement (semantic and instance ids on the voxels both sides hold), and for fusion the
mesh's Chamfer distance (symmetric mean nearest-vertex distance, metres).

Pass / fail. A float tensor passes when its shape and dtype match and max-abs <= atol +
rtol * (largest recorded magnitude); integer and bool tensors (coordinates, labels,
counts) must be equal: a tolerance on floats does not excuse a voxel that flipped. The
mesh passes when its faces are equal and its vertices are within the same float
tolerance. The default tolerance is 0: bit-identical.

Determinism. The same inputs, weights and torch thread count give bit-identical outputs
(checked by the tests: two runs diff equal, a replay of the golden passes at atol 0). The
thread count matters for one kernel family: dense convolutions (the backbone's conv2d,
oneDNN) split their reductions by thread count, so at another count the backbone
features differ by ~1e-6 (7e-7 max-abs on the tiny test scene at 1 vs 2 threads) and
everything after them by as much (TSDF ~4e-7); the pure-PyTorch sparse convolutions are
thread-count independent. Replay therefore runs at the recorded thread count
(`summary.json` beside the recording) unless `--threads` says otherwise; to replay at
another count or on another CPU, give `--atol 1e-4` (floats), knowing that a voxel whose
occupancy sits on the threshold could still flip.

Defaults read from the run's `summary.json` beside the recording (when there is one):
its `checkpoint` (a relative path is taken relative to that folder, then to the current
folder) and its `threads`; else the shipped weights and torch's current thread count.

Diff. Two MCAP recordings of ours: the same table over every tensor topic (frame-kind
stages such as capture and pose in one row each), the mesh messages, and one row per
Foxglove topic (messages byte for byte). Two `.rrd` files: `rerun rrd compare
--unordered` on copies without the `perf/` subtree (timings always differ) and re-chunked
(`rerun.chunk` collect with the LIVE optimisation profile: the batcher groups rows by wall
time, so two identical runs chunk differently), each written under one recording id
(each run has its own). `rerun rrd compare` 0.41 has no option to leave out entities and
`rerun rrd filter --drop-entity` takes exact paths only, hence the copies.

Goldens: `recordings/golden/` holds a recording of a generated tiny scene made with a
tiny seeded checkpoint (`make_golden`, `eprecon replay --regenerate-golden`); see
`recordings/README.md`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.record import mcap_sink, paths

# Stages replay knows how to re-run, in dataflow order.
REPLAY_STAGES = ("pose", "keyframes", "depth_prior", "recon", "panoptic", "fusion")
# Every stage a run records, in dataflow order (what diff orders its rows by).
RUN_STAGES = ("capture", "pose", "keyframes", "depth_prior", "recon", "panoptic", "fusion")

_BF16_SUFFIX = ".bf16"  # as pipeline.stages.model stores bfloat16 tensors
_RRD_COMPARE_TIMEOUT_S = 600.0

# The golden recording: a generated tiny room through the tiny model preset.
GOLDEN_DIR = Path("recordings") / "golden"
GOLDEN_RECORDING = "recording.mcap"
GOLDEN_CHECKPOINT = "tiny.safetensors"
GOLDEN_FRAMES = 100  # 23 keyframes: fragments of 9, 9 and 5, none empty
GOLDEN_SIZE = (64, 48)  # width, height: the tiny model's input size, so ~2 MB in all
GOLDEN_SCENE_SEED = 3  # seeds 0-2 walk out of the tiny FBVs (an empty fragment)
GOLDEN_NET_SEED = 2


class ReplayError(Exception):
    """A recording, checkpoint or argument that replay / diff / profile cannot use.
    `str()` is one line naming the file."""


# --------------------------------------------------------------------------- comparison


@dataclass(frozen=True)
class Tolerance:
    """How far a float tensor may be from the recorded one: max-abs <= atol + rtol *
    (largest recorded magnitude). Integer and bool tensors must be equal."""

    atol: float = 0.0
    rtol: float = 0.0

    def allows(self, max_abs: float, scale: float) -> bool:
        return max_abs <= self.atol + self.rtol * scale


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
    if name.endswith(_BF16_SUFFIX) and a.dtype == np.int16:
        import torch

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


# --------------------------------------------------------------------------- recordings


class Recording:
    """One of our MCAP recordings, read lazily, topic by topic.

    Raises (on open):
        ReplayError: missing, not an MCAP file, unreadable, or without any eprecon
            tensor topic (not ours).
    """

    def __init__(self, path: str | Path) -> None:
        from eprecon.data.frames import DataError

        self.path = Path(path)
        if not self.path.exists():
            raise ReplayError(f"{self.path}: recording is missing")
        if not self.path.is_file():
            raise ReplayError(f"{self.path}: is not a file (give a .mcap recording)")
        try:
            self.topics = _topics(self.path)
            self.metadata = mcap_sink.read_metadata(self.path)
            self.complete = mcap_sink.recording_is_complete(self.path)
        except DataError as err:
            raise ReplayError(str(err)) from None
        except Exception as err:  # any decoding failure of a damaged file
            raise ReplayError(f"{self.path}: corrupt recording ({type(err).__name__}: "
                              f"{_first_line(err)})") from None
        prefix = paths.TOPIC_TENSORS + "/"
        self.stages = [t[len(prefix):-len("/out")] for t, schema in self.topics.items()
                       if t.startswith(prefix) and t.endswith("/out")
                       and schema == paths.TENSOR_SET_MESSAGE]
        if not self.stages:
            raise ReplayError(f"{self.path}: not an eprecon recording (no "
                              f"{paths.TOPIC_TENSORS}/<stage>/out tensor topics)")

    def iter_stage(self, stage: str) -> Iterator[Any]:
        """The stage's `TensorRecord`s in file order (checksums verified)."""
        from eprecon.data.frames import DataError

        try:
            yield from mcap_sink.iter_tensors(self.path, paths.tensor_topic(stage))
        except DataError as err:
            raise ReplayError(str(err)) from None
        except ReplayError:
            raise
        except Exception as err:
            raise ReplayError(f"{self.path}: corrupt recording ({type(err).__name__}: "
                              f"{_first_line(err)})") from None

    def stage(self, stage: str) -> dict[int, Any]:
        """index -> `TensorRecord` of one stage (empty when not recorded)."""
        if stage not in self.stages:
            return {}
        return {r.index: r for r in self.iter_stage(stage)}

    def raw_messages(self, topic: str) -> list[bytes]:
        """The serialized messages of one topic, in file order."""
        try:
            # The private reader handles a killed run's file (no index) as well.
            return [m.data for _, _, m in mcap_sink._iter_raw(self.path, {topic})]
        except Exception as err:
            raise ReplayError(f"{self.path}: corrupt recording ({type(err).__name__}: "
                              f"{_first_line(err)})") from None

    def meshes(self) -> list[MeshData]:
        """The scene meshes on `/scene/mesh`, in order (one per fragment, then the final
        one at end of stream)."""
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        out = []
        for data in self.raw_messages(paths.TOPIC_MESH):
            update = SceneUpdate()
            update.ParseFromString(data)
            tris = [t for e in update.entities for t in e.triangles]
            if not tris:
                out.append(MeshData(np.zeros((0, 3)), np.zeros((0, 3), np.int64)))
                continue
            tri = tris[0]
            verts = np.array([(p.x, p.y, p.z) for p in tri.points],
                             dtype=np.float64).reshape(-1, 3)
            faces = np.asarray(tri.indices, dtype=np.int64).reshape(-1, 3)
            out.append(MeshData(verts, faces))
        return out


def _topics(path: Path) -> dict[str, str]:
    """topic -> schema name of the channels with messages: from the summary of a complete
    file (no message is read), else by scanning (`recorded_topics`)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # not indexed, or not an MCAP file: the scan below tells
            summary = None
    if summary is not None and summary.statistics is not None:
        counts = summary.statistics.channel_message_counts
        out = {}
        for cid, channel in sorted(summary.channels.items()):
            if counts.get(cid, 0) > 0:
                schema = summary.schemas.get(channel.schema_id)
                out.setdefault(channel.topic, schema.name if schema is not None else "")
        return out
    return mcap_sink.recorded_topics(path)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else ""


@dataclass(frozen=True)
class RunFacts:
    """What the run that made a recording says about itself (its summary.json).

    Attributes:
        summary_path: the summary found beside the recording, or None.
        checkpoint: the checkpoint it names, resolved (None: none named or not found).
        checkpoint_named: the checkpoint as the summary names it.
        threads: the torch thread count it ran with.
        model: the model preset name.
    """

    summary_path: Path | None
    checkpoint: Path | None
    checkpoint_named: str | None
    threads: int | None
    model: str | None


def run_facts(recording: Path) -> RunFacts:
    """The facts of `recording`'s run from `summary.json` in its folder, when the
    recording is a finished run's `recording.mcap` (a failed run's
    `recording.partial.mcap` sits beside the summary of an earlier run)."""
    from pipeline.run import RECORDING_NAME

    path = recording.parent / "summary.json"
    if recording.name != f"{RECORDING_NAME}.mcap" or not path.is_file():
        return RunFacts(None, None, None, None, None)
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return RunFacts(None, None, None, None, None)
    named = summary.get("checkpoint")
    resolved = None
    if isinstance(named, str) and named:
        p = Path(named)
        for candidate in ([p] if p.is_absolute() else [path.parent / p, p]):
            if candidate.is_file():
                resolved = candidate
                break
    threads = summary.get("threads")
    return RunFacts(path, resolved, named if isinstance(named, str) else None,
                    int(threads) if isinstance(threads, int) else None,
                    summary.get("model") if isinstance(summary.get("model"), str) else None)


def _load_net(checkpoint: Path, device: str, cue_tta: bool = True) -> Any:
    from eprecon.inference import load_model
    from eprecon.model.checkpoint import CheckpointError

    try:
        return load_model(checkpoint, device, cue_tta=cue_tta)
    except CheckpointError as err:
        raise ReplayError(str(err)) from None


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[int]:
    import torch

    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(int(n))
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


# --------------------------------------------------------------------------- replay


@dataclass(frozen=True)
class ReplayConfig:
    """One `eprecon replay`.

    Attributes:
        recording: the MCAP recording.
        stages: which of `REPLAY_STAGES` to re-run (None: every recorded one).
        checkpoint: the weights; None: the run's (summary.json), else the shipped ones.
        tolerance: see `Tolerance` (default: bit-identical).
        threads: torch threads; None: the run's (summary.json), else torch's current.
        device: torch device of the network.
    """

    recording: str | Path
    stages: tuple[str, ...] | None = None
    checkpoint: str | Path | None = None
    tolerance: Tolerance = Tolerance()
    threads: int | None = None
    device: str = "cpu"


@dataclass
class _Replayer:
    """The state one replay shares between its stages."""

    rec: Recording
    net: Any
    bf16: bool
    tol: Tolerance

    def call(self, prepare: Callable[[], Any], run: Callable[[Any], Any]
             ) -> tuple[Any, float, str]:
        """(result, ms, error line) of `run(prepare())`, timing `run` only: `prepare`
        rebuilds the stage's input from the recording (and, for recon, its state)."""
        try:
            arg = prepare()
        except Exception as e:  # a recording without the tensors this code expects
            return None, 0.0, (f"cannot rebuild its recorded input: {type(e).__name__}: "
                               f"{_first_line(e)}")
        t0 = time.perf_counter()
        try:
            out, err = run(arg), ""
        except Exception as e:  # the current code failing on a recorded input
            out, err = None, f"raised {type(e).__name__}: {_first_line(e)}"
        return out, (time.perf_counter() - t0) * 1000.0, err


def parse_stages(text: str | None) -> tuple[str, ...] | None:
    """"recon,panoptic" -> ("recon", "panoptic"); ReplayError naming the choices."""
    if text is None or not text.strip():
        return None
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in REPLAY_STAGES]
    if bad:
        raise ReplayError(f"--stages: unknown stage {bad[0]!r}; choose from "
                          f"{', '.join(REPLAY_STAGES)}")
    return names


def replay(config: ReplayConfig) -> Report:
    """Re-run every recorded stage on its recorded inputs and compare (module docstring).

    Raises:
        ReplayError: a missing / corrupt / foreign recording, or unusable weights.
    """
    from pipeline.run import shipped_checkpoint

    rec = Recording(config.recording)
    facts = run_facts(rec.path)
    if config.checkpoint is not None:
        checkpoint = Path(config.checkpoint)
        source = "--checkpoint"
    elif facts.checkpoint is not None:
        checkpoint, source = facts.checkpoint, f"the run's ({facts.summary_path})"
    else:
        checkpoint, source = shipped_checkpoint(), "the shipped weights"
        if not checkpoint.is_file():
            named = f" (its summary names {facts.checkpoint_named}, not found)" \
                if facts.checkpoint_named else ""
            raise ReplayError(f"{rec.path}: no weights to replay with{named}: the shipped "
                              f"{checkpoint} is not there either; pass --checkpoint FILE")
    # A run with `--no-cue-tta` says so in its run_config (runs with the default do not).
    cue_tta = rec.metadata.get("run_config", {}).get("cue_tta") != "false"
    net = _load_net(checkpoint, config.device, cue_tta)
    if facts.model is not None and net.config.name != facts.model:
        raise ReplayError(f"{checkpoint}: a {net.config.name!r} model, but {rec.path} was "
                          f"recorded with a {facts.model!r} model")
    wanted = config.stages or REPLAY_STAGES
    notes = [] if rec.complete else ["the recording is incomplete (a killed run): "
                                     "replaying what it holds"]
    threads = config.threads if config.threads is not None else facts.threads
    with _torch_threads(threads) as threads_used:
        # bfloat16 autocast shows in the recording: its tensors are stored as bits.
        bf16 = False
        if "depth_prior" in rec.stages:
            records = rec.iter_stage("depth_prior")
            first = next(records, None)
            records.close()
            bf16 = first is not None and any(n.endswith(_BF16_SUFFIX) for n in first.tensors)
        r = _Replayer(rec, net, bf16, config.tolerance)
        rows: list[RowDiff] = []
        for stage in REPLAY_STAGES:
            if stage not in wanted:
                continue
            if stage not in rec.stages:
                notes.append(f"stage {stage!r} is not in the recording")
                continue
            rows += _REPLAY[stage](r)
    if facts.threads is not None and threads_used != facts.threads:
        notes.append(f"replayed at {threads_used} threads, recorded at {facts.threads}: "
                     f"dense-convolution outputs may differ by ~1e-6 (see --atol)")
    settings = {"checkpoint": str(checkpoint), "checkpoint_from": source,
                "model": net.config.name, "threads": threads_used,
                "recorded_threads": facts.threads, "bf16": bf16, "device": config.device,
                "atol": config.tolerance.atol, "rtol": config.tolerance.rtol,
                "stages": list(wanted)}
    return Report("replay", str(rec.path), str(checkpoint), settings, rows, notes)


def _frame_row(stage: str, pairs: Iterator[tuple[int, dict, dict | None, float, str]],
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


def _replay_pose(r: _Replayer) -> list[RowDiff]:
    from pipeline.messages import FrameMsg
    from pipeline.stages.pose import GivenPoseStage, _up_matrix

    meta = r.rec.metadata
    method = meta.get("pose", {}).get("method")
    if method != "dataset" or "capture" not in r.rec.stages:
        why = f"poses from {method or 'an unknown source'}" if method != "dataset" \
            else "no capture topic"
        return [RowDiff("pose", "frames", skipped=True,
                        note=f"not re-run: {why} (only a dataset's own poses are in the "
                             f"recording)")]
    up_axis = meta.get("capture", {}).get("up_axis", "unknown")
    try:
        scale = float(meta.get("pose", {}).get("scale", "1"))
    except ValueError:
        scale = 1.0
    stage = GivenPoseStage(None, up_from_world=_up_matrix(up_axis), scale=scale)

    def pairs() -> Iterator[tuple[int, dict, dict | None, float, str]]:
        recorded = r.rec.iter_stage("pose")
        for cap in r.rec.iter_stage("capture"):
            ref = next(recorded, None)
            if ref is None:
                return
            out, ms, err = r.call(
                lambda c=cap: FrameMsg.from_tensors(c.index, c.timestamp_s, c.tensors),
                stage.process)
            got = out[0].tensors() if out else None
            if got is not None and "image" not in ref.tensors:
                got.pop("image", None)  # recorded on the capture topic only
            yield cap.index, ref.tensors, got, ms, err

    return [_frame_row("pose", pairs(), r.tol)]


def _with_images(frames: Iterator[Any], captured: Iterator[Any]) -> Iterator[Any]:
    """Frame records with their images: a pose record holds none (the capture topic does,
    see `pipeline.record.tee.FRAME_IMAGE_STAGE`); both topics list every frame in order."""
    for rec in frames:
        if "image" not in rec.tensors:
            cap = next(captured, None)
            while cap is not None and cap.index < rec.index:
                cap = next(captured, None)
            if cap is None or cap.index != rec.index:
                raise ReplayError(f"frame {rec.index}: its image is not on the capture "
                                  f"topic")
            rec = dataclasses.replace(rec, tensors={**rec.tensors,
                                                    "image": cap.tensors["image"]})
        yield rec


def recorded_z_up(metadata: dict[str, dict[str, str]]) -> bool:
    """Whether the run's poses were +z up, as `pipeline.run` decides from the pose
    stage's `z_up`: SfM, or given poses whose source has a known up axis."""
    pose = metadata.get("pose")
    if pose is not None:
        return pose.get("method") == "sfm" or not pose.get("up_from", "unknown").startswith(
            "unknown")
    # A killed run's file lacks the pose summary (written at end of stream): the
    # source's up axis is what decides for given poses.
    return metadata.get("capture", {}).get("up_axis", "unknown") != "unknown"


def keyframe_stage_for(net: Any, metadata: dict[str, dict[str, str]]) -> Any:
    """The keyframe stage a run builds for this network and these recorded poses (the
    FBV floor at -0.2 m when the poses are +z up, as `pipeline.run` decides from the pose
    stage's `z_up`: SfM, or given poses whose source has a known up axis), with the
    run's plane sweep (`run_config`'s `mvs`; none in recordings made before it)."""
    from eprecon.geometry.mvs import MvsConfig
    from pipeline.stages.keyframes import KeyframeStage

    z_up = recorded_z_up(metadata)
    mc = net.config
    mvs = None
    raw = metadata.get("run_config", {}).get("mvs")
    if raw not in (None, "null"):
        try:
            fields = json.loads(raw)
            mvs = MvsConfig(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in fields.items()})
        except (ValueError, TypeError) as err:
            raise ReplayError(f"the recording's run_config has an unusable mvs ({err})") \
                from None
    return KeyframeStage(max_depth_m=mc.max_depth_m, voxel_size_m=mc.voxel_size_m,
                         dims=tuple(mc.fbv_dims), fbv_z_min_m=-0.2 if z_up else None,
                         mvs=mvs)


def _replay_keyframes(r: _Replayer) -> list[RowDiff]:
    from pipeline.messages import FrameMsg

    if "pose" not in r.rec.stages:
        return [RowDiff("keyframes", "-", skipped=True, note="not re-run: no pose topic")]
    recorded = r.rec.stage("keyframes")
    stage = keyframe_stage_for(r.net, r.rec.metadata)
    windows: list[tuple[Any, float, str]] = []
    ms = 0.0
    error = ""
    for rec in _with_images(r.rec.iter_stage("pose"), r.rec.iter_stage("capture")
                            if "capture" in r.rec.stages else iter(())):
        out, call_ms, err = r.call(
            lambda p=rec: FrameMsg.from_tensors(p.index, p.timestamp_s, p.tensors),
            stage.process)
        ms += call_ms
        if err:
            error = f"frame {rec.index}: {err}"
            break
        for w in out or []:
            windows.append((w, ms, ""))
            ms = 0.0
    if not error:
        # Also for a cut recording: a window only the re-run made is left out below.
        out, call_ms, err = r.call(lambda: None, lambda _: stage.finish())
        ms += call_ms
        error = err
        for w in out or []:
            windows.append((w, ms, ""))
    made = {w.fragment: (w, t) for w, t, _ in windows}
    rows = []
    for fragment in sorted(set(recorded) | set(made)):
        ref = recorded.get(fragment)
        if ref is None:
            if not r.rec.complete:
                continue  # the cut came before this window was written
            rows.append(RowDiff("keyframes", str(fragment), fragment,
                                error="the re-run made a fragment the recording lacks"))
            continue
        if fragment not in made:
            rows.append(RowDiff("keyframes", str(fragment), fragment,
                                error=error or "the re-run made no such fragment"))
            continue
        w, t = made[fragment]
        row = compare_row("keyframes", str(fragment), fragment, ref.tensors, w.tensors(),
                          r.tol)
        row.ms = t
        rows.append(row)
    return rows


def _replay_depth_prior(r: _Replayer) -> list[RowDiff]:
    from pipeline.messages import KeyframeWindowMsg
    from pipeline.stages.model import DepthPriorStage

    stage = DepthPriorStage(r.net, bf16=r.bf16)
    windows = r.rec.stage("keyframes")
    rows = []
    for ref in r.rec.iter_stage("depth_prior"):
        f = ref.index
        if f not in windows:
            rows.append(RowDiff("depth_prior", str(f), f, skipped=True,
                                note="its keyframe window is not in the recording"))
            continue
        w = windows[f]
        out, ms, err = r.call(
            lambda w=w: KeyframeWindowMsg.from_tensors(w.index, w.timestamp_s, w.tensors),
            stage.process)
        rows.append(_model_row("depth_prior", f, ref.tensors, out, ms, err, r.tol))
    return rows


def _model_row(stage: str, fragment: int, ref: dict[str, np.ndarray], out: Any, ms: float,
               err: str, tol: Tolerance, skip: Sequence[str] = ()) -> RowDiff:
    if err or not out:
        return RowDiff(stage, str(fragment), fragment, ms=ms, error=err or "no output")
    row = compare_row(stage, str(fragment), fragment, ref, out[0].tensors(), tol, skip=skip)
    row.ms = ms
    return row


def _prior_payload(r: _Replayer, rec: Any) -> Any:
    """The depth-prior payload of a recorded fragment, on the network's device."""
    from pipeline.stages.model import DepthPriorPayload

    return DepthPriorPayload.from_tensors(rec.tensors, next(r.net.parameters()).device)


def _replay_recon(r: _Replayer) -> list[RowDiff]:
    from pipeline.messages import DepthPriorMsg
    from pipeline.stages.model import ReconPayload, ReconStage

    priors = r.rec.stage("depth_prior")
    device = next(r.net.parameters()).device
    rows = []
    for ref in r.rec.iter_stage("recon"):
        f = ref.index
        if f not in priors:
            rows.append(RowDiff("recon", str(f), f, skipped=True,
                                note="its depth prior is not in the recording"))
            continue

        def prepare(ref: Any = ref, f: int = f) -> tuple[Any, Any]:
            prior = _prior_payload(r, priors[f])
            # The GRU state the fragment read, as recorded: each fragment re-runs alone.
            stage = ReconStage(r.net, bf16=r.bf16)
            stage.state = ReconPayload.from_tensors(ref.tensors, prior, device).state_in
            return stage, DepthPriorMsg(f, ref.timestamp_s, prior)

        out, ms, err = r.call(prepare, lambda a: a[0].process(a[1]))
        # state_in/* is the recorded input, given back by the payload: not an output.
        rows.append(_model_row("recon", f, ref.tensors, out, ms, err, r.tol,
                               skip=("state_in/",)))
    return rows


def _replay_panoptic(r: _Replayer) -> list[RowDiff]:
    from pipeline.messages import VolumeMsg
    from pipeline.stages.model import PanopticStage, ReconPayload

    priors = r.rec.stage("depth_prior")
    recons = r.rec.stage("recon")
    device = next(r.net.parameters()).device
    stage = PanopticStage(r.net, bf16=r.bf16)
    rows = []
    for ref in r.rec.iter_stage("panoptic"):
        f = ref.index
        if f not in priors or f not in recons:
            rows.append(RowDiff("panoptic", str(f), f, skipped=True,
                                note="its depth prior or reconstruction is not recorded"))
            continue
        out, ms, err = r.call(
            lambda f=f, ts=ref.timestamp_s: VolumeMsg(f, ts, ReconPayload.from_tensors(
                recons[f].tensors, _prior_payload(r, priors[f]), device)),
            stage.process)
        rows.append(_model_row("panoptic", f, ref.tensors, out, ms, err, r.tol))
    return rows


def _tensor(t: dict[str, np.ndarray], name: str) -> Any:
    import torch

    if name + _BF16_SUFFIX in t:
        bits = torch.from_numpy(np.ascontiguousarray(t[name + _BF16_SUFFIX]))
        return bits.view(torch.bfloat16)
    return torch.from_numpy(np.ascontiguousarray(t[name]))


def panoptic_payload(t: dict[str, np.ndarray], index: int) -> Any:
    """A `PanopticPayload` rebuilt from its recorded tensors (what fusion reads; the
    fine features, which fusion does not read, come back empty)."""
    import torch

    from eprecon.geometry.volume import VoxelGrid
    from eprecon.model.types import LevelOutput, PanopticOutput
    from pipeline.stages.model import PanopticPayload

    grid = VoxelGrid(tuple(float(v) for v in t["fbv/origin_m"]),
                     float(t["fbv/voxel_size_m"][0]), tuple(int(v) for v in t["fbv/dims"]))
    coords = _tensor(t, "fine/coords")
    fine = LevelOutput(grid, coords, torch.zeros((coords.shape[0], 0)),
                       _tensor(t, "fine/occ_logits"), _tensor(t, "fine/tsdf"))
    pan = PanopticOutput(*(_tensor(t, f"panoptic/{n}") for n in (
        "coords", "semantic", "instance", "instance_labels", "instance_scores")),
        semantic_logits=(_tensor(t, "panoptic/semantic_logits")
                         if any(k.startswith("panoptic/semantic_logits") for k in t)
                         else None))
    return PanopticPayload(grid, fine, pan, int(t["fragment_index"][0]) if
                           "fragment_index" in t else index)


def _mesh_of(mesh: Any) -> MeshData:
    return MeshData(np.asarray(mesh.vertices, dtype=np.float64),
                    np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3))


def _replay_fusion(r: _Replayer) -> list[RowDiff]:
    from eprecon.fusion.mesh import scene_mesh
    from eprecon.fusion.scene import SceneConfig
    from pipeline.messages import PanopticMsg
    from pipeline.stages.fusion import FusionStage

    panoptic = r.rec.stage("panoptic")
    meshes = r.rec.meshes()
    stage = FusionStage(SceneConfig.for_poses(r.net.config.voxel_size_m,
                                              recorded_z_up(r.rec.metadata)),
                        refiner=r.net.refiner)
    rows = []
    broken = ""
    last = -1
    for ref in r.rec.iter_stage("fusion"):
        f = ref.index
        if broken or f != last + 1 or f not in panoptic:
            # The scene is rebuilt fragment by fragment: a gap stops the replay.
            broken = broken or (f"fragment {last + 1} is missing" if f != last + 1
                                else "its panoptic output is not recorded")
            rows.append(RowDiff("fusion", str(f), f, skipped=True, note=f"not re-run: "
                                f"{broken}"))
            continue
        last = f
        out, ms, err = r.call(
            lambda f=f, ts=ref.timestamp_s: PanopticMsg(
                f, ts, panoptic_payload(panoptic[f].tensors, f)),
            stage.process)
        row = _model_row("fusion", f, ref.tensors, out, ms, err, r.tol)
        if err:
            broken = f"fragment {f} could not be fused"  # the scene after it is unknown
        elif f < len(meshes):
            diffs, row.chamfer_m = compare_mesh(meshes[f], _mesh_of(
                scene_mesh(stage.mesh_cache)), r.tol)
            row.tensors += diffs
        rows.append(row)
    if not broken and rows and len(meshes) == len(rows) + 1:
        final, ms, err = r.call(lambda: None, lambda _: _mesh_of(stage.result().mesh))
        diffs, chamfer = ([], None) if err else compare_mesh(meshes[-1], final, r.tol)
        rows.append(RowDiff("fusion", "final", None, diffs, chamfer_m=chamfer, ms=ms,
                            error=err, note="the end-of-stream mesh"))
    return rows


_REPLAY = {"pose": _replay_pose, "keyframes": _replay_keyframes,
           "depth_prior": _replay_depth_prior, "recon": _replay_recon,
           "panoptic": _replay_panoptic, "fusion": _replay_fusion}


# --------------------------------------------------------------------------- diff


def _stage_order(stages: Sequence[str]) -> list[str]:
    known = [s for s in RUN_STAGES if s in stages]
    return known + sorted(s for s in stages if s not in RUN_STAGES)


def diff_recordings(a: str | Path, b: str | Path, tolerance: Tolerance = Tolerance()
                    ) -> Report:
    """Two MCAP recordings of ours compared: every stage's tensors (recording `a` is the
    reference), the meshes, and every Foxglove topic's messages byte for byte.

    Raises:
        ReplayError: either file missing, corrupt or not ours.
    """
    ra, rb = Recording(a), Recording(b)
    rows: list[RowDiff] = []
    notes = [f"{r.path} is incomplete (a killed run)" for r in (ra, rb) if not r.complete]
    for stage in _stage_order(list(dict.fromkeys([*ra.stages, *rb.stages]))):
        if stage not in ra.stages or stage not in rb.stages:
            side = ra if stage not in ra.stages else rb
            rows.append(RowDiff(stage, "-", error=f"not recorded in {side.path}"))
            continue
        ta, tb = ra.stage(stage), rb.stage(stage)
        kinds = {r.kind for r in [*ta.values(), *tb.values()]}
        if kinds == {"frame"}:
            def pairs(ta: dict = ta, tb: dict = tb
                      ) -> Iterator[tuple[int, dict, dict | None, float, str]]:
                for i in sorted(set(ta) | set(tb)):
                    if i not in ta or i not in tb:
                        yield i, ta.get(i, tb.get(i)).tensors, None, 0.0, \
                            f"recorded in only one ({ra.path if i in ta else rb.path})"
                        continue
                    yield i, ta[i].tensors, tb[i].tensors, 0.0, ""

            row = _frame_row(stage, pairs(), tolerance)
            row.ms = None
            rows.append(row)
            continue
        for i in sorted(set(ta) | set(tb)):
            if i not in ta or i not in tb:
                rows.append(RowDiff(stage, str(i), i, error=f"fragment {i} recorded only in "
                                    f"{ra.path if i in ta else rb.path}"))
                continue
            rows.append(compare_row(stage, str(i), i, ta[i].tensors, tb[i].tensors,
                                    tolerance))
    ma, mb = ra.meshes(), rb.meshes()
    fusion_rows = {r.fragment: r for r in rows if r.stage == "fusion" and r.fragment is not None}
    # Mesh k belongs to fragment k; the one after the last fragment is the final mesh.
    for k in range(max(len(ma), len(mb))):
        diffs, chamfer = compare_mesh(ma[k] if k < len(ma) else None,
                                      mb[k] if k < len(mb) else None, tolerance)
        if k in fusion_rows:
            fusion_rows[k].tensors += diffs
            fusion_rows[k].chamfer_m = chamfer
        else:
            final = k == len(fusion_rows)
            rows.append(RowDiff("fusion", "final" if final else f"mesh {k}", None, diffs,
                                chamfer_m=chamfer,
                                note="the end-of-stream mesh" if final else ""))
    tensor_topics = {paths.tensor_topic(s) for s in [*ra.stages, *rb.stages]}
    for topic in sorted((set(ra.topics) | set(rb.topics)) - tensor_topics):
        rows.append(_topic_row(ra, rb, topic))
    settings = {"atol": tolerance.atol, "rtol": tolerance.rtol}
    return Report("diff", str(ra.path), str(rb.path), settings, rows, notes)


def _topic_row(ra: Recording, rb: Recording, topic: str) -> RowDiff:
    """A Foxglove topic: equal when both hold the same messages, byte for byte, in order."""
    if topic not in ra.topics or topic not in rb.topics:
        side = ra if topic not in ra.topics else rb
        return RowDiff(f"topic {topic}", "messages", error=f"not recorded in {side.path}")
    xa, xb = ra.raw_messages(topic), rb.raw_messages(topic)
    equal = sum(1 for p, q in zip(xa, xb) if p == q)
    ok = len(xa) == len(xb) == equal
    note = f"{equal} of {max(len(xa), len(xb))} messages equal"
    if len(xa) != len(xb):
        note += f" ({len(xa)} vs {len(xb)} messages)"
    return RowDiff(f"topic {topic}", "messages", error="" if ok else note, note=note,
                   items=max(len(xa), len(xb)))


@dataclass(frozen=True)
class RrdDiff:
    """`rerun rrd compare` of two .rrd files without their `perf/` timings.

    Attributes:
        equal: the comparison succeeded.
        message: rerun's verdict (its first lines when they differ).
        command: what was run (on the filtered copies).
    """

    a: Path
    b: Path
    equal: bool
    message: str
    command: list[str]


def _rrd_without_perf(src: Path, dst: Path) -> None:
    import rerun.chunk as rrc

    store = rrc.RrdReader(str(src)).stream().drop(content=f"/{paths.PERF}/**").collect(
        optimize=rrc.OptimizationProfile.LIVE)
    # One recording id for both copies: every run has its own, and the copies must
    # compare on content only.
    store.write_rrd(str(dst), application_id=paths.APP_ID, recording_id="eprecon-diff")


def diff_rrd(a: str | Path, b: str | Path) -> RrdDiff:
    """Compare two Rerun recordings through `rerun rrd compare --unordered`, with the
    `perf/` subtree left out and both re-chunked (see the module docstring).

    Raises:
        ReplayError: a missing or unreadable file, or no rerun CLI.
    """
    a, b = Path(a), Path(b)
    for p in (a, b):
        if not p.is_file():
            raise ReplayError(f"{p}: recording is missing")
        with open(p, "rb") as f:
            if f.read(4)[:3] != b"RRF":
                raise ReplayError(f"{p}: not a Rerun recording (.rrd)")
    with tempfile.TemporaryDirectory(prefix="eprecon-rrd-diff-") as tmp:
        copies = [Path(tmp) / "a.rrd", Path(tmp) / "b.rrd"]
        for src, dst in zip((a, b), copies):
            try:
                _rrd_without_perf(src, dst)
            except Exception as err:  # a damaged file: rerun's own errors vary
                raise ReplayError(f"{src}: cannot read the Rerun recording "
                                  f"({type(err).__name__}: {_first_line(err)})") from None
        command = [sys.executable, "-m", "rerun", "rrd", "compare", "--unordered",
                   *map(str, copies)]
        try:
            done = subprocess.run(command, capture_output=True, text=True,
                                  timeout=_RRD_COMPARE_TIMEOUT_S, check=False)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise ReplayError(f"rerun rrd compare could not run: {err}") from None
    if done.returncode == 0:
        return RrdDiff(a, b, True, "equal (perf/ left out)", command)
    return RrdDiff(a, b, False, _rrd_verdict(done.stderr + done.stdout, copies, (a, b)),
                   command)


def _rrd_verdict(text: str, copies: Sequence[Path], originals: Sequence[Path]) -> str:
    """One line from `rerun rrd compare`'s output (which dumps whole chunk tables): its
    verdict lines and the entities of the chunks that differ, with the copies' names
    put back."""
    import re

    for copy, original in zip(copies, originals):
        text = text.replace(str(copy), str(original))
    verdict = [re.sub(r"^Error: current directory Ok\([^)]*\): ", "", line).strip()
               for line in text.splitlines()
               if line.startswith("Error") or "could not be matched" in line]
    entities = list(dict.fromkeys(re.findall(r"rerun:entity_path: (\S+)", text)))
    shown = ", ".join(entities[:6]) + (f" and {len(entities) - 6} more"
                                       if len(entities) > 6 else "")
    line = " ".join(v.rstrip(":") for v in verdict if v) or "they differ"
    return f"differ: {line}" + (f"; entities: {shown}" if entities else "")


# --------------------------------------------------------------------------- golden


def golden_network(seed: int = GOLDEN_NET_SEED) -> Any:
    """The golden's network: the tiny preset, randomly initialised from `seed` but
    pushed to produce output everywhere (every voxel occupied, TSDFs of both signs so
    there is a surface, every query a chair so there are instances), as the tests'
    `tiny_network`."""
    import dataclasses

    import torch

    from eprecon.model.network import EPRecon
    from eprecon.model.presets import get_preset

    tiny = get_preset("tiny")
    # Drawn without the cues and the voxel semantic head, then widened for them (zero
    # depth-cue inputs, see `EPRecon.widen_weights`; the semantic heads drawn apart): the
    # levels' and queries' random weights, and so the golden's surfaces and instances, do
    # not depend on whether the preset has them; their heads still run.
    plain = dataclasses.replace(
        tiny, recon=dataclasses.replace(tiny.recon, depth_cue=False),
        panoptic=dataclasses.replace(tiny.panoptic, semantic_weight=0.0, semantic_cue=False,
                                     semantic_from="queries"))
    torch.manual_seed(seed)
    net = EPRecon(plain).eval()
    if plain != tiny:
        with torch.random.fork_rng():  # the draws below stay those of `seed`
            widened = EPRecon(tiny).eval()
        widened.load_state_dict(widened.widen_weights(net.state_dict(), plain), strict=False)
        net = widened
    with torch.no_grad():
        for level in net.recon.levels:
            level.occ_head[-1].weight.zero_()
            level.occ_head[-1].bias.fill_(2.0)
            level.tsdf_head[-1].weight.normal_(0.0, 3.0)
            level.tsdf_head[-1].bias.zero_()
        net.depth_prior.head[-1].bias.fill_(10.0)
        net.panoptic.class_head.weight.zero_()
        net.panoptic.class_head.bias.zero_()
        net.panoptic.class_head.bias[4] = 8.0  # ScanNet-20 training id 4: chair
    return net


def golden_dir() -> Path:
    """`recordings/golden` of this checkout."""
    from pipeline.run import repo_root

    return repo_root() / GOLDEN_DIR


def content_digest(path: str | Path) -> str:
    """sha256 of what a golden file holds, independent of how it was serialized:

    - a recording (.mcap): every tensor (topic, index, name, dtype, shape, bytes), in
      (topic, index) order, and every Foxglove topic's messages; metadata records are
      left out (they name the temporary folder the scene was generated in);
    - a checkpoint (.safetensors): every tensor (name, dtype, shape, bytes) by name and
      the metadata as sorted JSON (safetensors writes its metadata map in no fixed
      order, so the bytes of two saves of one network differ);
    - anything else: its bytes.
    """
    path = Path(path)
    h = hashlib.sha256()
    if path.suffix == ".mcap":
        rec = Recording(path)
        for stage in sorted(rec.stages):
            for r in sorted(rec.iter_stage(stage), key=lambda r: r.index):
                h.update(f"{stage}/{r.index}".encode())
                for name in sorted(r.tensors):
                    a = np.ascontiguousarray(r.tensors[name])
                    h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
                    h.update(a.tobytes())
        tensor_topics = {paths.tensor_topic(s) for s in rec.stages}
        for topic in sorted(set(rec.topics) - tensor_topics):
            h.update(topic.encode())
            for data in rec.raw_messages(topic):
                h.update(hashlib.sha256(data).digest())
    elif path.suffix == ".safetensors":
        from safetensors import safe_open

        with safe_open(str(path), framework="np") as f:
            h.update(json.dumps(f.metadata() or {}, sort_keys=True).encode())
            for name in sorted(f.keys()):
                a = np.ascontiguousarray(f.get_tensor(name))
                h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
                h.update(a.tobytes())
    else:
        h.update(path.read_bytes())
    return h.hexdigest()


@dataclass(frozen=True)
class GoldenResult:
    """What `make_golden` wrote: name -> (path, bytes, content digest before (None: no
    such file), content digest after); see `content_digest`."""

    out_dir: Path
    files: dict[str, tuple[Path, int, str | None, str]]
    summary: dict[str, Any]


def _digest_or_none(path: Path) -> str | None:
    """The content digest of an earlier golden file; None when absent or unreadable
    (a regeneration replaces it either way)."""
    if not path.is_file():
        return None
    try:
        return content_digest(path)
    except Exception:  # a damaged earlier golden is what regeneration is for
        return None


def make_golden(out_dir: str | Path | None = None) -> GoldenResult:
    """Make the golden recording: a generated tiny room (`GOLDEN_FRAMES` frames at
    `GOLDEN_SIZE`, seed `GOLDEN_SCENE_SEED`, the synthetic `tiny` preset) through the
    whole pipeline (sync, 1 thread, no .rrd) with `golden_network()` saved as the tiny
    checkpoint. Writes `recording.mcap`, `summary.json` (its checkpoint relative:
    `tiny.safetensors`) and `tiny.safetensors` into `out_dir` (default:
    `recordings/golden`), replacing what is there. Deterministic: the same code makes the
    same tensors."""
    from eprecon.data.synthetic import generate_scene, get_preset
    from eprecon.model.checkpoint import save_checkpoint
    from pipeline.run import RunConfig, RunError, run

    out = Path(out_dir) if out_dir is not None else golden_dir()
    with tempfile.TemporaryDirectory(prefix="eprecon-golden-") as tmp:
        work = Path(tmp)
        preset = dataclasses.replace(get_preset("tiny"), width=GOLDEN_SIZE[0],
                                     height=GOLDEN_SIZE[1])
        scene = generate_scene(work / "scene", 0, frames=GOLDEN_FRAMES,
                               seed=GOLDEN_SCENE_SEED, preset=preset)
        net = golden_network()
        ckpt = save_checkpoint(work / GOLDEN_CHECKPOINT, net, net.config)
        try:
            result = run(RunConfig(scene, work / "run", checkpoint=ckpt, sync=True, threads=1,
                                   rrd=False, progress=False, handle_sigint=False))
        except RunError as err:
            raise ReplayError(f"the golden run failed: {err}") from None
        summary = dict(result.summary)
        summary.update(checkpoint=GOLDEN_CHECKPOINT, out=".",
                       input=f"generated: synthetic 'tiny' preset, {GOLDEN_FRAMES} frames at "
                             f"{GOLDEN_SIZE[0]}x{GOLDEN_SIZE[1]}, seed {GOLDEN_SCENE_SEED} "
                             f"(pipeline.replay.make_golden)")
        (work / "run" / "summary.json").write_text(json.dumps(summary, indent=1) + "\n",
                                                   encoding="utf-8")
        out.mkdir(parents=True, exist_ok=True)
        files = {}
        for name, src in ((GOLDEN_RECORDING, work / "run" / "recording.mcap"),
                          ("summary.json", work / "run" / "summary.json"),
                          (GOLDEN_CHECKPOINT, ckpt)):
            dst = out / name
            before = _digest_or_none(dst)
            tmp_dst = out / f".{name}.tmp"
            shutil.copyfile(src, tmp_dst)
            tmp_dst.replace(dst)
            files[name] = (dst, dst.stat().st_size, before, content_digest(dst))
    return GoldenResult(out, files, summary)
