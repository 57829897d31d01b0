"""The runs' CSV logs: rows appended with a header, truncated at a resumed step, read
back as series."""

from __future__ import annotations

from eprecon.train.logs import CsvLog, read_series


def test_append_truncate_read_known_answer(tmp_path):
    path = tmp_path / "train.csv"
    log = CsvLog(path)
    log.load(None)
    for step in (1, 2, 3):
        log.append({"step": step, "loss": 1.0 / step})
    assert path.read_text().splitlines() == ["step,loss", "1,1", "2,0.5", "3,0.333333"]
    # A resumed run at step 2: the later row goes, the columns stay.
    with open(path, "a") as f:
        f.write("oops,not a number\n")
    resumed = CsvLog(path)
    resumed.load(2)
    assert path.read_text().splitlines() == ["step,loss", "1,1", "2,0.5"]
    resumed.append({"step": 3, "loss": 0.25, "new": 7})  # a key the header lacks: left out
    assert path.read_text().splitlines()[-1] == "3,0.25"
    assert resumed.series("loss") == ([1.0, 2.0, 3.0], [1.0, 0.5, 0.25])
    assert resumed.series("missing") == ([], [])
    assert read_series(path) == {"loss": ([1, 2, 3], [1.0, 0.5, 0.25])}
    # A fresh start removes the old log.
    CsvLog(path).load(None)
    assert not path.exists()
    missing = CsvLog(tmp_path / "missing.csv")
    missing.load(5)  # nothing to resume: nothing written
    assert not (tmp_path / "missing.csv").exists() and missing.columns is None


def test_read_series_skips_bad_rows_and_cells(tmp_path):
    # A row without a usable step goes; so do cells that are not finite numbers.
    (tmp_path / "val.csv").write_text("step,a,b\nx,1,2\n1e400,3,4\n5,nan,7\n6,inf,oops\n",
                                      encoding="utf-8")
    assert read_series(tmp_path / "val.csv") == {"b": ([5], [7.0])}
    assert read_series(tmp_path / "missing.csv") == {}
