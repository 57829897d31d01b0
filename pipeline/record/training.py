"""A training run's logs as a Rerun recording: `OUT/train.rrd`.

`eprecon train` writes its losses to `train.csv` and its validation losses and metrics to
`val.csv` (`eprecon.train.logs`); this puts every numeric column of both on the `step`
timeline under `training/train/<column>` and `training/val/<column>`, so that a run's
curves can be browsed, and two runs compared, in the Rerun viewer. It is rebuilt from the
CSVs, which are the source of truth (they survive a kill and are truncated on resume), so
a resumed run's recording holds exactly the rows its CSVs do.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import rerun as rr

from eprecon.train.logs import read_series
from pipeline.record import paths

RECORDING_NAME = "train.rrd"
LOGS = (("train", "train.csv"), ("val", "val.csv"))


def write_training_recording(run_dir: str | Path, path: str | Path | None = None,
                             *, app_id: str = paths.APP_ID) -> Path | None:
    """Write `run_dir`'s `train.csv` and `val.csv` to an `.rrd` file (default
    `run_dir/train.rrd`) and return its path; None when neither log has a row yet.

    The file is written next to its final name and then moved there, so an interrupted
    write leaves the previous recording as it was.
    """

    run_dir = Path(run_dir)
    series = {log: read_series(run_dir / name) for log, name in LOGS}
    if not any(series.values()):
        return None
    target = Path(path) if path is not None else run_dir / RECORDING_NAME
    tmp = target.with_name(target.name + ".tmp")
    stream = rr.RecordingStream(app_id, recording_id=str(uuid.uuid4()))
    stream.save(tmp)
    try:
        for log, columns in series.items():
            for column, (steps, values) in columns.items():
                stream.send_columns(
                    paths.training_entity(log, column),
                    indexes=[rr.TimeColumn(paths.TIMELINE_STEP, sequence=steps)],
                    columns=rr.Scalars.columns(scalars=values))
        stream.flush()
    finally:
        stream.disconnect()
    os.replace(tmp, target)
    return target
