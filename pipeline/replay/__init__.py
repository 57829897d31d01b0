"""`eprecon replay` and `eprecon diff`: recordings as regression tests.

    report = replay(ReplayConfig("out/demo/recording.mcap"))   # re-run, compare
    report = diff_recordings("a.mcap", "b.mcap")               # two recordings
    result = diff_rrd("a.rrd", "b.rrd")                        # through `rerun rrd compare`

Replay (`replayer`). Every recorded stage is re-run on its *recorded* inputs, one
fragment at a time, with the current code and the given weights, and its outputs are
compared with the recorded ones; each stage is isolated, so the first stage that differs
is where a change took effect. It runs at the recorded torch thread count, which is what
makes it bit-identical.

Comparison (`compare`): max-abs and relative error per tensor, voxel IoU, label agreement
and the mesh's Chamfer distance per row; floats within atol + rtol * (largest recorded
magnitude), integers and bools equal; the default tolerance is 0 (bit-identical).

Diff (`diff`): two MCAP recordings through the same table, plus every Foxglove topic
byte for byte; two `.rrd` files through `rerun rrd compare` without the `perf/` timings.

Recordings (`recording`): the MCAP reader, the run's `summary.json` facts, and content
digests. Goldens (`golden`): `recordings/golden/` holds a recording of a generated tiny
scene made with a tiny seeded checkpoint (`make_golden`, `eprecon replay
--regenerate-golden`); see `recordings/README.md`.
"""

from __future__ import annotations

from pipeline.replay.compare import (
    MeshData,
    Report,
    RowDiff,
    TensorDiff,
    Tolerance,
    chamfer_m,
    compare_arrays,
    compare_mesh,
    compare_row,
    label_agreement,
    set_iou,
    voxel_iou,
)
from pipeline.replay.diff import RrdDiff, diff_recordings, diff_rrd
from pipeline.replay.golden import (
    GOLDEN_CHECKPOINT,
    GOLDEN_DIR,
    GOLDEN_FRAMES,
    GOLDEN_NET_SEED,
    GOLDEN_RECORDING,
    GOLDEN_SCENE_SEED,
    GOLDEN_SIZE,
    GoldenResult,
    golden_dir,
    golden_network,
    make_golden,
)
from pipeline.replay.recording import (
    REPLAY_STAGES,
    RUN_STAGES,
    Recording,
    ReplayError,
    RunFacts,
    content_digest,
    run_facts,
)
from pipeline.replay.replayer import (
    ReplayConfig,
    keyframe_stage_for,
    panoptic_payload,
    parse_stages,
    recorded_z_up,
    replay,
)

__all__ = [
    "GOLDEN_CHECKPOINT",
    "GOLDEN_DIR",
    "GOLDEN_FRAMES",
    "GOLDEN_NET_SEED",
    "GOLDEN_RECORDING",
    "GOLDEN_SCENE_SEED",
    "GOLDEN_SIZE",
    "REPLAY_STAGES",
    "RUN_STAGES",
    "GoldenResult",
    "MeshData",
    "Recording",
    "ReplayConfig",
    "ReplayError",
    "Report",
    "RowDiff",
    "RrdDiff",
    "RunFacts",
    "TensorDiff",
    "Tolerance",
    "chamfer_m",
    "compare_arrays",
    "compare_mesh",
    "compare_row",
    "content_digest",
    "diff_recordings",
    "diff_rrd",
    "golden_dir",
    "golden_network",
    "keyframe_stage_for",
    "label_agreement",
    "make_golden",
    "panoptic_payload",
    "parse_stages",
    "recorded_z_up",
    "replay",
    "run_facts",
    "set_iou",
    "voxel_iou",
]
