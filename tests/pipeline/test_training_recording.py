"""`OUT/train.rrd`: a training run's CSV logs as Rerun scalars on the `step` timeline."""

from __future__ import annotations

from pathlib import Path

from pipeline.record import paths
from pipeline.record.training import write_training_recording


def _series(rrd: Path) -> dict[str, tuple[list[int], list[float]]]:
    import rerun.chunk as rrc

    out: dict[str, tuple[list[int], list[float]]] = {}
    for chunk in rrc.RrdReader(str(rrd)).stream().filter(
            content=[f"/{paths.TRAINING}/**"]).to_chunks():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        scalar = next(n for n in names if n.startswith("Scalars:"))
        steps, values = out.setdefault(str(chunk.entity_path).strip("/"), ([], []))
        steps += [int(s) for s in batch.column(paths.TIMELINE_STEP).to_pylist()]
        values += [v[0] for v in batch.column(scalar).to_pylist()]
    return out


def _write(path: Path, text: str) -> None:
    path.write_text(text, encoding="utf-8")


def test_csv_columns_become_scalars_on_the_step_timeline(tmp_path: Path):
    _write(tmp_path / "train.csv", "step,lr,total\n50,0.001,1.5\n100,0.0005,1.25\n")
    # A metric a validation could not compute is an empty cell; it is left out, not 0.
    _write(tmp_path / "val.csv", "step,miou,fscore\n100,40.5,\n200,41.25,0.5\n")
    rrd = write_training_recording(tmp_path)
    assert rrd == tmp_path / "train.rrd" and rrd.is_file()
    assert not (tmp_path / "train.rrd.tmp").exists()
    got = _series(rrd)
    assert got["training/train/total"] == ([50, 100], [1.5, 1.25])
    assert got["training/train/lr"] == ([50, 100], [0.001, 0.0005])
    assert got["training/val/miou"] == ([100, 200], [40.5, 41.25])
    assert got["training/val/fscore"] == ([200], [0.5])
    assert not any(k.endswith("/step") for k in got)


def test_rebuilt_from_the_logs_each_time(tmp_path: Path):
    _write(tmp_path / "train.csv", "step,total\n1,3.0\n2,2.0\n")
    write_training_recording(tmp_path)
    # A resumed run truncates its CSV and goes on: the recording follows the CSV.
    _write(tmp_path / "train.csv", "step,total\n1,3.0\n2,2.5\n3,2.25\n")
    rrd = write_training_recording(tmp_path)
    assert _series(rrd)["training/train/total"] == ([1, 2, 3], [3.0, 2.5, 2.25])


def test_no_logs_no_recording(tmp_path: Path):
    assert write_training_recording(tmp_path) is None
    _write(tmp_path / "train.csv", "step,total\n")
    assert write_training_recording(tmp_path) is None
    assert not (tmp_path / "train.rrd").exists()
