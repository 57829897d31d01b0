"""Recording a run: Rerun (.rrd) and MCAP (Foxglove schemas + exact tensors).

    Recorder.open(out_dir, rrd=True, mcap=True) -> Recorder   (the graph's observer)
    RerunSink(path, recording_id=...), McapSink(path)
    read_tensors(path, topic=None) -> [TensorRecord]           (checksums verified)

Entity paths and topics: `pipeline.record.paths`.
"""

from __future__ import annotations

import importlib
from typing import Any

# Imported when first used, so that `pipeline.record.paths` and the .rrd writer's process
# (`pipeline.record.rerun_writer`) load neither torch nor the sinks.
_EXPORTS = {
    "McapSink": "pipeline.record.mcap_sink",
    "Recorder": "pipeline.record.tee",
    "RerunSink": "pipeline.record.rerun_sink",
    "TensorRecord": "pipeline.record.mcap_read",
    "iter_tensors": "pipeline.record.mcap_read",
    "read_metadata": "pipeline.record.mcap_read",
    "read_tensors": "pipeline.record.mcap_read",
    "recorded_topics": "pipeline.record.mcap_read",
    "recording_is_complete": "pipeline.record.mcap_read",
}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'pipeline.record' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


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
