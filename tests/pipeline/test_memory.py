"""pipeline.memory: the free heap given back, the arena limit, and where there is no
glibc, nothing done."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pipeline import memory

_HAS_GLIBC = memory._glibc() is not None

# Frees 200 MB of heap blocks (64 KB each: below malloc's mmap threshold) while the last
# block keeps the heap's top in use, so that malloc cannot shrink the heap by itself.
_FRAGMENTED = """
import ctypes, sys
from pipeline.memory import release_free_heap

def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0

libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
blocks = []
for _ in range(3200):
    p = libc.malloc(64 * 1024)
    ctypes.memset(p, 1, 64 * 1024)
    blocks.append(p)
for p in blocks[:-1]:
    libc.free(p)
before = rss_mb()
released = release_free_heap()
print(before, rss_mb(), released)
"""


@pytest.mark.skipif(not _HAS_GLIBC, reason="glibc's malloc only")
def test_release_free_heap_gives_freed_blocks_back() -> None:
    out = subprocess.run([sys.executable, "-c", _FRAGMENTED], capture_output=True,
                         text=True, check=True).stdout.split()
    before, after, released = float(out[0]), float(out[1]), out[2]
    assert released == "True"
    # 200 MB freed but held before the call; most of it returned by it.
    assert before - after > 150.0, (before, after)


@pytest.mark.skipif(not _HAS_GLIBC, reason="glibc's malloc only")
def test_limit_heap_arenas_is_accepted() -> None:
    # In a child, because the limit is process-wide.
    code = "from pipeline.memory import limit_heap_arenas; print(limit_heap_arenas(2))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "True"


def test_limit_heap_arenas_rejects_zero() -> None:
    with pytest.raises(ValueError, match="arenas must be >= 1"):
        memory.limit_heap_arenas(0)


def test_without_glibc_nothing_is_done(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(memory, "_glibc", lambda: None)
    assert memory.release_free_heap() is False
    assert memory.limit_heap_arenas(2) is False


def test_rerun_heap_purge_is_set_before_rerun_loads_and_keeps_the_users_value():
    code = (
        "import os\n"
        "from pipeline.memory import purge_rerun_heap_promptly as p\n"
        "os.environ['MIMALLOC_ABANDONED_PAGE_PURGE'] = '0'\n"
        "first = p()\n"
        "import rerun\n"
        "print(first, p(), os.environ['MIMALLOC_PURGE_DELAY'],"
        " os.environ['MIMALLOC_ABANDONED_PAGE_PURGE'])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["True", "False", "0", "0"]
