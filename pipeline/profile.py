"""`eprecon profile`: where a run's time goes.

    result = profile("out/demo")        # table, profile.json, profile.png

Where the timings come from:
- a run's folder, or a recording with its `.rrd` beside it (and the parts after it,
  `paths.recording_parts`): the per-call timings the run logged as Rerun Scalars
  (`perf/<stage>/process_ms` and `perf/<stage>/wait_ms`; the model and fusion stages on
  the `fragment` timeline, one sample per fragment; capture, pose and keyframes on the
  `frame` timeline, one per frame), read back with `rerun.chunk`.
  The MCAP holds no timings on purpose (two recordings of one input must be equal), so
  this is the only per-fragment record of a run's latencies. `summary.json` beside it
  gives keyframes per second (over the run's wall time) and peak memory.
- a recording alone (no `.rrd`): the stages are re-run on it (`pipeline.replay`) and
  timed, one after the other in this thread: no overlap, so no queue waits, and
  keyframes per second is over the sum of the stage times; peak memory is this
  process's.

Per fragment: a fragment-timeline stage's sample is its time on that fragment; a
frame-timeline stage's is the sum over the frames that went into the fragment (frame i
belongs to the first fragment whose last keyframe is at or after it, read from the FBV
entity, which carries both timelines; the frames after the last fragment's last keyframe
go to the last fragment, which is emitted at end of stream). `profile.png` stacks the
stages' per-fragment times bar by bar, so a bar's height is that fragment's path through
every stage (its latency without queueing) and the tallest segment is the stage that
bounds the throughput.

A Chrome trace of one fragment is `eprecon run --torch-profile`
(`pipeline.trace.FragmentTrace`).
"""

from __future__ import annotations

import json
import math
import resource
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun.chunk as rrc

from eprecon.data.groundtruth.store import atomic_write_bytes
from pipeline.record import paths
from pipeline.replay import RUN_STAGES, ReplayConfig, ReplayError, replay

PROFILE_JSON = "profile.json"
PROFILE_PNG = "profile.png"
# Stages timed when a recording is profiled by replaying it (pose replays only a
# dataset's own poses, and then costs nothing).
_REPLAY_TIMED = ("keyframes", "depth_prior", "recon", "panoptic", "fusion")
# BGR, one per stage (the eprecon train plots' palette family).
_PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
            (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class StageProfile:
    """One stage's latencies.

    Attributes:
        name: the stage.
        timeline: "frame" or "fragment": what one call handles.
        calls: calls timed.
        p50_ms, p95_ms, max_ms, mean_ms: of the per-call process times.
        total_s: all its calls.
        mean_wait_ms, max_wait_ms: time blocked waiting for its input, per call.
        fragment_ms: its time on each fragment (see the module docstring), in fragment
            order; fragment_p50_ms / fragment_p95_ms / fragment_max_ms summarise it.
        fragment_wait_ms: its input waits on each fragment.
    """

    name: str
    timeline: str
    calls: int
    p50_ms: float
    p95_ms: float
    max_ms: float
    mean_ms: float
    total_s: float
    mean_wait_ms: float
    max_wait_ms: float
    fragment_ms: list[float]
    fragment_p50_ms: float
    fragment_p95_ms: float
    fragment_max_ms: float
    fragment_wait_ms: list[float]

    def as_dict(self) -> dict[str, Any]:
        r = _round
        return {"timeline": self.timeline, "calls": self.calls, "p50_ms": r(self.p50_ms),
                "p95_ms": r(self.p95_ms), "max_ms": r(self.max_ms), "mean_ms": r(self.mean_ms),
                "total_s": r(self.total_s), "mean_wait_ms": r(self.mean_wait_ms),
                "max_wait_ms": r(self.max_wait_ms),
                "fragment_p50_ms": r(self.fragment_p50_ms),
                "fragment_p95_ms": r(self.fragment_p95_ms),
                "fragment_max_ms": r(self.fragment_max_ms),
                "fragment_ms": [r(v) for v in self.fragment_ms],
                "fragment_wait_ms": [r(v) for v in self.fragment_wait_ms]}


@dataclass
class ProfileResult:
    """A profile: per-stage figures, the run's throughput and memory, what was written.

    Attributes:
        input: what was profiled.
        source: "recording.rrd" style path of the timings, or "replay".
        stages: in dataflow order.
        fragments, keyframes: counts.
        keyframes_per_s: the run's (over its wall time), or the replay's (over the sum
            of the stage times).
        peak_rss_mb: the run's peak memory (summary.json), or this process's (replay).
        wall_s: the run's wall time (None for a replay).
        end_of_input_s: the stages' end-of-stream work in the run (summary.json), or None.
        files: "profile.json", "profile.png" -> where written.
        notes: what else is worth knowing.
    """

    input: str
    source: str
    stages: list[StageProfile]
    fragments: int
    keyframes: int | None
    keyframes_per_s: float | None
    peak_rss_mb: float | None
    wall_s: float | None
    end_of_input_s: float | None = None
    files: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def fragment_total_ms(self) -> list[float]:
        """Each fragment's time summed over the stages (the stacked bar's height)."""
        totals = np.zeros(self.fragments)
        for s in self.stages:
            if len(s.fragment_ms) == self.fragments:
                totals += np.asarray(s.fragment_ms)
        return totals.tolist()

    def as_dict(self) -> dict[str, Any]:
        return {"input": self.input, "source": self.source, "fragments": self.fragments,
                "keyframes": self.keyframes,
                "keyframes_per_s": _round(self.keyframes_per_s),
                "peak_rss_mb": _round(self.peak_rss_mb), "wall_s": _round(self.wall_s),
                "end_of_input_s": _round(self.end_of_input_s),
                "fragment_total_ms": [_round(v) for v in self.fragment_total_ms],
                "stages": {s.name: s.as_dict() for s in self.stages}, "notes": self.notes}

    def table(self) -> str:
        """The stages' figures, one line each, then throughput and memory."""
        head = ("stage", "timeline", "calls", "p50_ms", "p95_ms", "max_ms", "frag_p50_ms",
                "frag_p95_ms", "frag_max_ms", "wait_ms")
        rows = [head] + [(s.name, s.timeline, str(s.calls), f"{s.p50_ms:.1f}",
                          f"{s.p95_ms:.1f}", f"{s.max_ms:.1f}", f"{s.fragment_p50_ms:.1f}",
                          f"{s.fragment_p95_ms:.1f}", f"{s.fragment_max_ms:.1f}",
                          f"{s.mean_wait_ms:.1f}") for s in self.stages]
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        lines = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w)
                           for i, (c, w) in enumerate(zip(r, widths))) for r in rows]
        kfs = "-" if self.keyframes_per_s is None else f"{self.keyframes_per_s:.2f}"
        mem = "-" if self.peak_rss_mb is None else f"{self.peak_rss_mb:.0f} MB"
        lines.append(f"{self.fragments} fragments, {self.keyframes or 0} keyframes, {kfs} "
                     f"keyframes/s, peak memory {mem} (timings from {self.source})")
        if self.end_of_input_s is not None and self.wall_s:
            lines.append(f"end of input: {self.end_of_input_s:.2f} s, "
                         f"{100 * self.end_of_input_s / self.wall_s:.1f} % of the run")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _round(v: float | None, digits: int = 3) -> float | None:
    return None if v is None else round(float(v), digits)


def _stats(values: list[float]) -> tuple[float, float, float]:
    """(p50, p95, max) of `values` (zeros when empty)."""
    if not values:
        return 0.0, 0.0, 0.0
    a = np.asarray(values, dtype=np.float64)
    p50, p95 = (float(v) for v in np.percentile(a, [50, 95]))
    return p50, p95, float(a.max())


def stage_profile(name: str, timeline: str, process_ms: list[float], wait_ms: list[float],
                  fragment_ms: list[float], fragment_wait_ms: list[float]) -> StageProfile:
    """A `StageProfile` from a stage's per-call and per-fragment samples."""
    p50, p95, mx = _stats(process_ms)
    f50, f95, fmx = _stats(fragment_ms)
    return StageProfile(
        name, timeline, len(process_ms), p50, p95, mx,
        float(np.mean(process_ms)) if process_ms else 0.0, float(np.sum(process_ms)) / 1000.0,
        float(np.mean(wait_ms)) if wait_ms else 0.0, max(wait_ms, default=0.0),
        list(fragment_ms), f50, f95, fmx, list(fragment_wait_ms))


# --------------------------------------------------------------------------- from a run


@dataclass(frozen=True)
class _Series:
    timeline: str
    index: np.ndarray  # (N,) int64 frame or fragment of each sample
    ms: np.ndarray  # (N,) float64


def _read_chunks(rrd: Path) -> list[Any]:
    try:
        return rrc.RrdReader(str(rrd)).stream().filter(
            content=[f"/{paths.PERF}/**", f"/{paths.FBV}"]).to_chunks()
    except Exception as err:  # rerun's reader errors vary by damage
        raise ReplayError(f"{rrd}: cannot read the Rerun recording ({type(err).__name__}: "
                          f"{str(err).strip().splitlines()[0] if str(err).strip() else ''})"
                          ) from None


def read_rrd_timings(rrd: Path | list[Path]
                     ) -> tuple[dict[str, dict[str, _Series]], dict[int, int]]:
    """The `perf/<stage>/<what>` Scalars of a run's .rrd (or of all its parts, in order),
    and fragment -> the frame of its last keyframe (from the FBV entity, which is on both
    timelines).

    Raises:
        ReplayError: a file cannot be read as a Rerun recording.
    """

    files = [rrd] if isinstance(rrd, Path) else list(rrd)
    chunks = [c for f in files for c in _read_chunks(f)]
    raw: dict[tuple[str, str], list[tuple[str, list[int], list[float]]]] = {}
    last_frame: dict[int, int] = {}
    for chunk in chunks:
        entity = str(chunk.entity_path).strip("/")
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if entity == paths.FBV:
            if "fragment" in names and "frame" in names:
                for f, fr in zip(batch.column("fragment").to_pylist(),
                                 batch.column("frame").to_pylist()):
                    if f is not None and fr is not None:
                        last_frame[int(f)] = int(fr)
            continue
        parts = entity.split("/")
        scalar = next((n for n in names if n.startswith("Scalars:")), None)
        if len(parts) != 3 or scalar is None:
            continue
        timeline = paths.TIMELINE_FRAGMENT if paths.TIMELINE_FRAGMENT in names else \
            paths.TIMELINE_FRAME if paths.TIMELINE_FRAME in names else None
        if timeline is None:
            continue
        idx = batch.column(timeline).to_pylist()
        vals = [v[0] if v else math.nan for v in batch.column(scalar).to_pylist()]
        raw.setdefault((parts[1], parts[2]), []).append((timeline, idx, vals))
    out: dict[str, dict[str, _Series]] = {}
    for (stage, what), parts_ in raw.items():
        timeline = parts_[0][0]
        idx = np.concatenate([np.asarray(p[1], dtype=np.int64) for p in parts_])
        ms = np.concatenate([np.asarray(p[2], dtype=np.float64) for p in parts_])
        order = np.argsort(idx, kind="stable")
        out.setdefault(stage, {})[what] = _Series(timeline, idx[order], ms[order])
    return out, last_frame


def _fragment_of_frames(frames: np.ndarray, last_frame: dict[int, int]) -> np.ndarray:
    """(N,) fragment of each frame index (see the module docstring); -1 when unknown."""
    if not last_frame:
        return np.full(len(frames), -1, dtype=np.int64)
    fragments = np.array(sorted(last_frame), dtype=np.int64)
    ends = np.array([last_frame[f] for f in fragments], dtype=np.int64)
    pos = np.searchsorted(ends, frames, side="left")
    return fragments[np.minimum(pos, len(fragments) - 1)]


def _per_fragment(series: _Series | None, fragments: int, last_frame: dict[int, int]
                  ) -> list[float]:
    if series is None or fragments == 0:
        return []
    if series.timeline == paths.TIMELINE_FRAGMENT:
        owner = series.index
    else:
        owner = _fragment_of_frames(series.index, last_frame)
    keep = (owner >= 0) & (owner < fragments)
    sums = np.bincount(owner[keep], weights=series.ms[keep], minlength=fragments)
    return sums[:fragments].tolist()


def _read_summary(folder: Path) -> dict[str, Any]:
    path = folder / "summary.json"
    try:
        return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def profile_rrd(rrd: Path, summary: dict[str, Any]) -> ProfileResult:
    """A profile from a run's logged timings (`rrd` and the parts after it,
    `paths.recording_parts`) and its summary (may be empty)."""
    timings, last_frame = read_rrd_timings(paths.recording_parts(rrd) or [rrd])
    if not timings:
        raise ReplayError(f"{rrd}: holds no timings (no {paths.PERF}/ entities)")
    fragment_counts = [int(s["process_ms"].index.max()) + 1 for s in timings.values()
                       if "process_ms" in s and s["process_ms"].timeline ==
                       paths.TIMELINE_FRAGMENT and s["process_ms"].index.size]
    fragments = max([*fragment_counts, len(last_frame)], default=0)
    order = [s for s in RUN_STAGES if s in timings] + sorted(
        s for s in timings if s not in RUN_STAGES)
    stages = []
    for name in order:
        proc, wait = timings[name].get("process_ms"), timings[name].get("wait_ms")
        if proc is None:
            continue
        stages.append(stage_profile(
            name, proc.timeline, proc.ms.tolist(), [] if wait is None else wait.ms.tolist(),
            _per_fragment(proc, fragments, last_frame),
            _per_fragment(wait, fragments, last_frame)))
    notes = []
    if not summary:
        notes.append("no summary.json beside the recording: no keyframes/s or peak memory")
    return ProfileResult(str(rrd), str(rrd), stages, fragments, summary.get("keyframes"),
                         summary.get("keyframes_per_s"), summary.get("peak_rss_mb"),
                         summary.get("wall_s"), summary.get("end_of_input_s"), notes=notes)


def profile_replay(recording: Path, checkpoint: str | Path | None = None,
                   threads: int | None = None) -> ProfileResult:
    """A profile measured by re-running the recording's stages (see the module docstring)."""
    report = replay(ReplayConfig(recording, stages=_REPLAY_TIMED, checkpoint=checkpoint,
                                 threads=threads))
    rows = [r for r in report.rows if r.fragment is not None and r.ms is not None]
    fragments = max((r.fragment + 1 for r in rows), default=0)
    stages = []
    keyframes = 0
    for name in _REPLAY_TIMED:
        mine = sorted((r for r in rows if r.stage == name), key=lambda r: r.fragment)
        if not mine:
            continue
        per = [0.0] * fragments
        for r in mine:
            per[r.fragment] = float(r.ms)
        ms = [float(r.ms) for r in mine]
        stages.append(stage_profile(name, paths.TIMELINE_FRAGMENT, ms, [], per,
                                    [0.0] * fragments))
        if name == "keyframes":
            keyframes = sum(int(next((t.shape_a[0] for t in r.tensors
                                      if t.name == "frame_indices" and t.shape_a), 0))
                            for r in mine)
    total_s = sum(s.total_s for s in stages)
    notes = [f"measured by replaying {recording} at {report.settings['threads']} thread(s), "
             f"stages one after the other (no overlap, no queue waits)"]
    if not report.passed:
        notes.append(f"the replay differs from the recording: {report.verdict()}")
    return ProfileResult(str(recording), "replay", stages, fragments, keyframes or None,
                         keyframes / total_s if total_s > 0 and keyframes else None,
                         _peak_rss_mb(), None, notes=notes)


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


def profile(input_path: str | Path, out_dir: str | Path | None = None,
            checkpoint: str | Path | None = None, threads: int | None = None
            ) -> ProfileResult:
    """Profile a run's folder, a `.rrd`, or an MCAP recording; print nothing, write
    `profile.json` and `profile.png` into `out_dir` (default: the input's folder).

    Raises:
        ReplayError: nothing to profile there, or an unreadable recording.
    """
    path = Path(input_path)
    if not path.exists():
        raise ReplayError(f"{path}: no such folder or recording")
    if path.is_dir():
        folder = path
        rrd, mcap = path / "recording.rrd", path / "recording.mcap"
    elif path.suffix.lower() == ".rrd":
        folder, rrd, mcap = path.parent, path, None
    elif path.suffix.lower() == ".mcap":
        folder, rrd, mcap = path.parent, path.with_suffix(".rrd"), path
    else:
        raise ReplayError(f"{path}: give a run's folder, a .rrd or a .mcap recording")
    if rrd.is_file():
        result = profile_rrd(rrd, _read_summary(folder))
    elif mcap is not None and mcap.is_file():
        result = profile_replay(mcap, checkpoint, threads)
    else:
        raise ReplayError(f"{path}: no recording.rrd or recording.mcap to profile")
    out = Path(out_dir) if out_dir is not None else folder
    try:
        out.mkdir(parents=True, exist_ok=True)
        result.files[PROFILE_JSON] = _write_json(out / PROFILE_JSON, result.as_dict())
        result.files[PROFILE_PNG] = plot_stacked(out / PROFILE_PNG, result)
    except OSError as err:
        raise ReplayError(f"--out {out}: cannot write there ({err.strerror or err})") from None
    return result


def _write_json(path: Path, data: dict[str, Any]) -> Path:
    text = json.dumps(data, indent=1) + "\n"
    atomic_write_bytes(path, lambda f: f.write(text.encode("utf-8")))
    return path


# --------------------------------------------------------------------------- plot


def _ticks(hi: float, n: int = 6) -> list[float]:
    """0 and round 1-2-5 steps up to `hi`."""
    if hi <= 0:
        return [0.0]
    raw = hi / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    return [i * step for i in range(int(hi / step + 1e-9) + 1)]


def plot_stacked(path: str | Path, result: ProfileResult, size: tuple[int, int] = (960, 540)
                 ) -> Path:
    """`profile.png`: per fragment, the stages' times stacked in dataflow order (bottom
    first), with a legend; drawn with OpenCV (as the training curves are)."""

    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 170, 40, 50
    pw, ph = w - left - right, h - top - bottom
    font = cv2.FONT_HERSHEY_SIMPLEX
    black = (0, 0, 0)
    n = result.fragments
    series = [(s.name, np.asarray(s.fragment_ms, dtype=np.float64)) for s in result.stages
              if len(s.fragment_ms) == n and n > 0]
    title = f"per-fragment latency by stage (stacked, ms; timings from {result.source})"
    if len(title) > 110:
        title = title[:107] + "..."
    cv2.putText(img, title, (left, 24), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, "ms", (8, top - 8), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, "fragment", (left + pw // 2 - 30, h - 12), font, 0.45, black, 1,
                cv2.LINE_AA)
    totals = np.sum([v for _, v in series], axis=0) if series else np.zeros(0)
    y_hi = float(totals.max()) * 1.05 if totals.size and totals.max() > 0 else 1.0

    def v_of(y: float) -> int:
        return round(top + ph - y / y_hi * ph)

    for t in _ticks(y_hi):
        v = v_of(t)
        cv2.line(img, (left - 4, v), (left, v), black, 1)
        cv2.line(img, (left + 1, v), (left + pw - 1, v), (235, 235, 235), 1)
        cv2.putText(img, f"{t:g}", (4, v + 4), font, 0.4, black, 1, cv2.LINE_AA)
    if n > 0:
        slot = pw / n
        bar = max(1, round(slot * 0.7))
        label_every = max(1, math.ceil(n / 20))
        for f in range(n):
            u0 = round(left + f * slot + (slot - bar) / 2)
            base = 0.0
            for i, (_, values) in enumerate(series):
                top_y = base + float(values[f])
                if values[f] > 0:
                    cv2.rectangle(img, (u0, v_of(top_y)), (u0 + bar, v_of(base)),
                                  _PALETTE[i % len(_PALETTE)], -1)
                base = top_y
            if f % label_every == 0:
                cv2.putText(img, str(f), (u0 + bar // 2 - 4, top + ph + 16), font, 0.4,
                            black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), black, 1)
    # Legend, right of the plot, top entry = top of the stack.
    x0 = left + pw + 12
    for j, (i, (name, values)) in enumerate(reversed(list(enumerate(series)))):
        y = top + 10 + 20 * j
        cv2.rectangle(img, (x0, y), (x0 + 14, y + 12), _PALETTE[i % len(_PALETTE)], -1)
        label = f"{name} {float(np.median(values)):.0f}"
        cv2.putText(img, label, (x0 + 20, y + 11), font, 0.42, black, 1, cv2.LINE_AA)
    if series:
        y = top + 10 + 20 * len(series) + 6
        cv2.putText(img, "(median ms)", (x0, y + 11), font, 0.4, (90, 90, 90), 1, cv2.LINE_AA)
    path = Path(path)
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: could not encode the plot")
    atomic_write_bytes(path, lambda f: f.write(png.tobytes()))
    return path

