"""Reading our MCAP recordings (`Recording`), the facts their run left beside them
(`run_facts`), and content digests of recordings and checkpoints (`content_digest`)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from eprecon.data.frames import DataError
from pipeline.record import mcap_read, mcap_sink, paths
from pipeline.replay.compare import MeshData
from pipeline.run import RECORDING_NAME

# Stages replay knows how to re-run, in dataflow order.
REPLAY_STAGES = ("pose", "keyframes", "depth_prior", "recon", "panoptic", "fusion")
# Every stage a run records, in dataflow order (what diff orders its rows by).
RUN_STAGES = ("capture", "pose", "keyframes", "depth_prior", "recon", "panoptic", "fusion")


class ReplayError(Exception):
    """A recording, checkpoint or argument that replay / diff / profile cannot use.
    `str()` is one line naming the file."""


class Recording:
    """One of our MCAP recordings, read lazily, topic by topic.

    Raises (on open):
        ReplayError: missing, not an MCAP file, unreadable, of a later recording format
            than this code reads, or without any eprecon tensor topic (not ours).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise ReplayError(f"{self.path}: recording is missing")
        if not self.path.is_file():
            raise ReplayError(f"{self.path}: is not a file (give a .mcap recording)")
        try:
            self.topics = _topics(self.path)
            self.metadata = mcap_read.read_metadata(self.path)
            self.complete = mcap_read.recording_is_complete(self.path)
        except DataError as err:
            raise ReplayError(str(err)) from None
        except Exception as err:  # any decoding failure of a damaged file
            raise ReplayError(f"{self.path}: corrupt recording ({type(err).__name__}: "
                              f"{first_line(err)})") from None
        try:
            self.format = mcap_sink.recording_format(self.metadata)
        except ValueError as err:
            raise ReplayError(f"{self.path}: {err}") from None
        if self.format > mcap_sink.RECORDING_FORMAT:
            raise ReplayError(f"{self.path}: recording format {self.format} is newer than "
                              f"this eprecon reads (up to {mcap_sink.RECORDING_FORMAT}): use "
                              f"the eprecon version that made it")
        prefix = paths.TOPIC_TENSORS + "/"
        self.stages = [t[len(prefix):-len("/out")] for t, schema in self.topics.items()
                       if t.startswith(prefix) and t.endswith("/out")
                       and schema == paths.TENSOR_SET_MESSAGE]
        if not self.stages and mcap_sink.recording_level(self.metadata) == "review":
            raise ReplayError(f"{self.path}: a review recording (--record review: the "
                              f"tensors as hashes only); replay and diff need one made "
                              f"with --record full")
        if not self.stages:
            raise ReplayError(f"{self.path}: not an eprecon recording (no "
                              f"{paths.TOPIC_TENSORS}/<stage>/out tensor topics)")

    def iter_stage(self, stage: str) -> Iterator[Any]:
        """The stage's `TensorRecord`s in file order (checksums verified)."""
        try:
            yield from mcap_read.iter_tensors(self.path, paths.tensor_topic(stage))
        except DataError as err:
            raise ReplayError(str(err)) from None
        except ReplayError:
            raise
        except Exception as err:
            raise ReplayError(f"{self.path}: corrupt recording ({type(err).__name__}: "
                              f"{first_line(err)})") from None

    def stage(self, stage: str) -> dict[int, Any]:
        """index -> `TensorRecord` of one stage (empty when not recorded)."""
        if stage not in self.stages:
            return {}
        return {r.index: r for r in self.iter_stage(stage)}

    def raw_messages(self, topic: str) -> list[bytes]:
        """The serialized messages of one topic, in file order."""
        try:
            # The private reader handles a killed run's file (no index) as well.
            return [m.data for _, _, m in mcap_read._iter_raw(self.path, {topic})]
        except Exception as err:
            raise ReplayError(f"{self.path}: corrupt recording ({type(err).__name__}: "
                              f"{first_line(err)})") from None

    def meshes(self) -> list[MeshData]:
        """The scene meshes on `/scene/mesh`, in order (one per fragment, then the final
        one at end of stream)."""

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
    return mcap_read.recorded_topics(path)


def first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else ""


@dataclass(frozen=True)
class RunFacts:
    """What the run that made a recording says about itself (its summary.json).

    Attributes:
        summary_path: the summary found beside the recording, or None.
        checkpoint: the checkpoint it names, resolved (None: none named or not found).
        checkpoint_named: the checkpoint as the summary names it.
        threads: the torch thread count its stages computed with.
        model: the model preset name.
        cpu_kernels: what picked torch's CPU kernels there (`eprecon.machine.cpu_kernels`:
            the CPU capability, model and vector extensions), or None (not recorded).
    """

    summary_path: Path | None
    checkpoint: Path | None
    checkpoint_named: str | None
    threads: int | None
    model: str | None
    cpu_kernels: str | None = None


def run_facts(recording: Path) -> RunFacts:
    """The facts of `recording`'s run from `summary.json` in its folder, when the
    recording is a finished run's `recording.mcap` (a failed run's
    `recording.partial.mcap` sits beside the summary of an earlier run)."""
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
    # A threaded run's stages computed at `stage_threads` (`pipeline.run`), not at the
    # run's thread count.
    threads = summary.get("stage_threads") or summary.get("threads")
    cpu = summary.get("cpu_kernels")
    return RunFacts(path, resolved, named if isinstance(named, str) else None,
                    int(threads) if isinstance(threads, int) else None,
                    summary.get("model") if isinstance(summary.get("model"), str) else None,
                    cpu if isinstance(cpu, str) else None)


def content_digest(path: str | Path) -> str:
    """sha256 of what a golden file holds, independent of how it was serialized:

    - a recording (.mcap): every tensor (topic, index, name, dtype, shape, bytes), in
      (topic, index) order, and every Foxglove topic's messages; metadata records are
      left out (they name the temporary folder the scene was generated in);
    - a checkpoint (.safetensors): every tensor (name, dtype, shape, bytes) by name and
      the metadata as sorted JSON (safetensors writes its metadata map in no fixed
      order, so the bytes of two saves of one network differ), with the model config
      as it loads (migrated to the current schema, defaults filled in) and without its
      schema version, so that files meaning the same network digest equal;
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

        from eprecon.model.checkpoint import CONFIG_KEY, CONFIG_VERSION_KEY, config_of_metadata

        with safe_open(str(path), framework="np") as f:
            meta = dict(f.metadata() or {})
            if CONFIG_KEY in meta:
                meta[CONFIG_KEY] = config_of_metadata(path, meta).to_json()
            meta.pop(CONFIG_VERSION_KEY, None)
            h.update(json.dumps(meta, sort_keys=True).encode())
            for name in sorted(f.keys()):
                a = np.ascontiguousarray(f.get_tensor(name))
                h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
                h.update(a.tobytes())
    else:
        h.update(path.read_bytes())
    return h.hexdigest()
