"""The runs' CSV logs: rows appended with a header, truncated at a resumed step, read
back as numeric columns."""

from __future__ import annotations

from eprecon.train.logs import append_row, read_columns, read_series, truncate_after_step


def test_append_truncate_read_known_answer(tmp_path):
    path = tmp_path / "train.csv"
    for step in (1, 2, 3):
        append_row(path, {"step": step, "loss": 1.0 / step})
    assert path.read_text().splitlines() == ["step,loss", "1,1", "2,0.5", "3,0.333333"]
    truncate_after_step(path, 2)
    append_row(path, {"step": 3, "loss": 0.25})
    with open(path, "a") as f:
        f.write("oops,not a number\n")
    cols = read_columns(path)
    assert cols == {"step": [1.0, 2.0, 3.0], "loss": [1.0, 0.5, 0.25]}
    truncate_after_step(path, 10)  # the unparsable row goes
    assert path.read_text().splitlines()[-1] == "3,0.25"
    assert read_columns(tmp_path / "missing.csv") == {}
    truncate_after_step(tmp_path / "missing.csv", 1)  # nothing to do


def test_read_series_skips_bad_rows_and_cells(tmp_path):
    # A row without a usable step goes; so do cells that are not finite numbers.
    (tmp_path / "val.csv").write_text("step,a,b\nx,1,2\n1e400,3,4\n5,nan,7\n6,inf,oops\n",
                                      encoding="utf-8")
    assert read_series(tmp_path / "val.csv") == {"b": ([5], [7.0])}
    assert read_series(tmp_path / "missing.csv") == {}
