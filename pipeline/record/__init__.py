"""Recording a run: Rerun (.rrd) and MCAP (Foxglove schemas + exact tensors).

    Recorder.open(out_dir, rrd=True, mcap=True) -> Recorder   (the graph's observer)
    RerunSink(path, recording_id=...), McapSink(path)
    read_tensors(path, topic=None) -> [TensorRecord]           (checksums verified)

Entity paths and topics: `pipeline.record.paths`.
"""

from __future__ import annotations

from pipeline.record.mcap_read import (
    TensorRecord,
    iter_tensors,
    read_metadata,
    read_tensors,
    recorded_topics,
    recording_is_complete,
)
from pipeline.record.mcap_sink import McapSink
from pipeline.record.rerun_sink import RerunSink
from pipeline.record.tee import Recorder

__all__ = [
    "McapSink",
    "Recorder",
    "RerunSink",
    "TensorRecord",
    "iter_tensors",
    "read_metadata",
    "read_tensors",
    "recorded_topics",
    "recording_is_complete",
]
