"""`benchmarks/fragment_latency.py` on unreadable input: one line, exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.data.fixtures import make_scannet

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "fragment_latency.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True,
                          text=True, timeout=300)


def test_scene_without_ground_truth_is_one_line(tmp_path: Path) -> None:
    make_scannet(tmp_path)
    (tmp_path / "splits.json").write_text(json.dumps({"train": [], "val": [],
                                                      "test": ["scene0000_00"]}))
    proc = _run("--data", str(tmp_path), "--presets", "cpu", "--threads", "1")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no ground truth" in lines[0] and "scene0000_00" in lines[0]
    # It failed before measuring anything.
    assert "matmul peak" not in proc.stdout


def test_missing_splits_is_one_line(tmp_path: Path) -> None:
    proc = _run("--data", str(tmp_path / "nowhere"))
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "splits.json" in proc.stderr
