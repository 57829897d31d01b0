"""`benchmarks/table_v.py`: the rows it prints and the arguments it refuses."""

from __future__ import annotations

import dataclasses

import pytest

from eprecon.model.presets import get_preset
from eprecon.model.refiner import RefinerConfig
from tests.benchmarks import load_benchmark


def _table_v():
    return load_benchmark("table_v")


def test_rows_in_the_papers_columns_with_and_without_the_refiner():
    figures = {"recall": 0.5, "precision": 0.75, "fscore": 0.6, "miou": 41.27,
               "ap50": 0.3, "ap25": None, "pq": 30.04}
    rows = {"ours": {"full": {"seen": figures}, "no_refiner": {"seen": dict(figures,
                                                                               miou=12.0)}},
            "voxels": {"full": {"benchmark": figures}}}
    table = _table_v().format_rows(rows, "seen").splitlines()
    assert table[0].startswith("| row | refiner | Recall | Prec | F-score | mIoU | AP50")
    # Two lines of "ours"; "voxels" has no figures under this protocol.
    assert table[2:] == ["| ours | yes | 0.500 | 0.750 | 0.600 | 41.3 | 0.300 | - | 30.0 |",
                         "| ours | no | 0.500 | 0.750 | 0.600 | 12.0 | 0.300 | - | 30.0 |"]


def test_bad_rows_are_refused(tmp_path, capsys):
    main = _table_v().main
    for row, said in (("nameonly", "NAME=CHECKPOINT"),
                      (f"x={tmp_path / 'missing.safetensors'}", "is not a file")):
        with pytest.raises(SystemExit) as err:
            main(["--scenes", str(tmp_path), "--row", row])
        assert err.value.code == 2 and said in capsys.readouterr().err


def test_rows_without_a_refiner_are_run_once():
    variants_for = _table_v().variants_for
    tiny = get_preset("tiny")
    assert tiny.refiner is None and variants_for(tiny) == "full"
    assert variants_for(dataclasses.replace(tiny, refiner=RefinerConfig())) == "full,no_refiner"
