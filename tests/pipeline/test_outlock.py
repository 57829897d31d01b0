"""One run per output folder: the lock, a second run refused in one line, a stale lock
taken over with a warning, nothing already in the folder touched."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.outlock import LOCK_NAME, FolderBusy, OutputLock

REPO = Path(__file__).resolve().parents[2]

# Holds the lock of argv[1] until stdin closes; says "held" once it has it.
_HOLDER = """
import sys
from pipeline.outlock import OutputLock
with OutputLock(sys.argv[1]):
    print("held", flush=True)
    sys.stdin.read()
"""


@pytest.fixture
def holder(tmp_path):
    """A live process holding the lock of tmp_path/out."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.stdout.readline().strip() == "held"
    yield out, proc
    proc.stdin.close()
    proc.wait(timeout=30)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_the_lock_records_its_holder_and_goes_with_it(tmp_path):
    out = tmp_path / "new" / "out"
    with OutputLock(out) as lock:
        record = json.loads((out / LOCK_NAME).read_text())
        assert record["pid"] == os.getpid() and record["started"] <= time.time()
        assert lock.stale is None
    assert not (out / LOCK_NAME).exists()
    lock.release()  # a second release does nothing


def test_a_live_holder_refuses_a_second_lock_naming_its_pid(holder):
    out, proc = holder
    with pytest.raises(FolderBusy) as err:
        OutputLock(out).acquire()
    msg = str(err.value)
    assert str(out) in msg and f"pid {proc.pid}" in msg and "\n" not in msg
    # The refusal left the holder's record as it was.
    assert json.loads((out / LOCK_NAME).read_text())["pid"] == proc.pid


def test_the_lock_is_free_again_once_the_holder_ends(holder):
    out, proc = holder
    proc.stdin.close()
    proc.wait(timeout=30)
    with OutputLock(out) as lock:
        assert lock.stale is None  # it ended cleanly and removed its file


def test_a_lock_left_by_a_killed_run_is_taken_over_with_a_note(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    pid = _dead_pid()
    (out / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": os.uname().nodename,
                                             "started": time.time() - 60}))
    with OutputLock(out) as lock:
        assert lock.stale and f"pid {pid}" in lock.stale and "did not end cleanly" in lock.stale
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_a_garbled_lock_file_is_taken_over(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).write_bytes(b"\x00not json")
    with OutputLock(out) as lock:
        assert lock.stale is None
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_run_on_a_folder_another_run_holds_is_one_line_and_touches_nothing(holder, capsys):
    out, proc = holder
    earlier = out / "mesh.ply"
    earlier.write_bytes(b"an earlier run's mesh")
    before = sorted(p.name for p in out.iterdir())
    scene = REPO / "recordings" / "golden" / "recording.mcap"
    code = main(["run", str(scene), "--out", str(out), "--threads", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and str(out) in err[0] and f"pid {proc.pid}" in err[0], err
    assert "Traceback" not in "\n".join(err)
    assert sorted(p.name for p in out.iterdir()) == before
    assert earlier.read_bytes() == b"an earlier run's mesh"


def test_bad_input_leaves_no_folder_behind(tmp_path, capsys):
    out = tmp_path / "never"
    code = main(["run", str(tmp_path / "missing.mp4"), "--out", str(out)])
    assert code == 2 and "missing.mp4" in capsys.readouterr().err
    assert not out.exists()


def test_run_takes_over_a_stale_lock_and_says_so(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    pid = _dead_pid()
    (out / LOCK_NAME).write_text(json.dumps({"pid": pid, "started": time.time() - 60}))
    golden = REPO / "recordings" / "golden"
    code = main(["run", str(golden / "recording.mcap"), "--out", str(out), "--threads", "1",
                 "--checkpoint", str(golden / "tiny.safetensors"), "--no-rrd"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"warning: {out}: took over the lock of a run that did not end cleanly (pid {pid}" \
        in err
    assert (out / "mesh.ply").is_file() and not (out / LOCK_NAME).exists()
