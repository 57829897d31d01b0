"""`eprecon diff`: two recordings compared.

Two MCAP recordings of ours (`diff_recordings`): the same table as a replay's over every
tensor topic (frame-kind stages such as capture and pose in one row each), the mesh
messages, and one row per Foxglove topic (messages byte for byte). Two `.rrd` files
(`diff_rrd`): `rerun rrd compare --unordered` on copies without the `perf/` subtree
(timings always differ) and re-chunked (`rerun.chunk` collect with the LIVE optimisation
profile: the batcher groups rows by wall time, so two identical runs chunk differently),
each written under one recording id (each run has its own). `rerun rrd compare` 0.41 has
no option to leave out entities and `rerun rrd filter --drop-entity` takes exact paths
only, hence the copies.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import rerun.chunk as rrc

from pipeline.record import paths
from pipeline.replay.compare import (
    EXACT,
    Report,
    RowDiff,
    Tolerance,
    compare_mesh,
    compare_row,
    frame_row,
)
from pipeline.replay.recording import RUN_STAGES, Recording, ReplayError, first_line

_RRD_COMPARE_TIMEOUT_S = 600.0


def _stage_order(stages: Sequence[str]) -> list[str]:
    known = [s for s in RUN_STAGES if s in stages]
    return known + sorted(s for s in stages if s not in RUN_STAGES)


def diff_recordings(a: str | Path, b: str | Path, tolerance: Tolerance = EXACT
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

            row = frame_row(stage, pairs(), tolerance)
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
                                  f"({type(err).__name__}: {first_line(err)})") from None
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
