"""The process's heap, kept from growing with the length of a walk; its peak.

A run allocates and frees hundreds of MB of tensors per fragment, of sizes that change
with every fragment's voxels, from several threads. glibc's malloc keeps what is freed
for reuse: inside up to 8 arenas per core (one per thread that met contention), and, once
a large block has been freed, it raises its mmap threshold, so that later large tensors
come from the arenas too. The free space fragments and is not given back: on a looped
demo walk (2026-12-24, AMD EPYC, 2 threads, no recording) RSS grew 1219 -> 1476 MB over
30 fragments while the scene's voxels stayed flat, and tracemalloc found < 1 MB of
Python / numpy objects growing. With at most 2 arenas and the free heap given back
after every fragment it stayed within 550-670 MB over 140 fragments.

Both calls are glibc's (`mallopt`, `malloc_trim`); elsewhere (macOS, musl) they do
nothing and say so by returning False.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import platform
import resource
import sys

# glibc's malloc.h.
_M_ARENA_MAX = -8


@functools.lru_cache(maxsize=1)
def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def limit_heap_arenas(arenas: int = 2) -> bool:
    """Let malloc create at most `arenas` arenas from now on (process-wide; arenas that
    already exist stay). Returns whether the limit was set."""
    if arenas < 1:
        raise ValueError(f"arenas must be >= 1, got {arenas}")
    libc = _glibc()
    return bool(libc is not None and libc.mallopt(_M_ARENA_MAX, int(arenas)) == 1)


def release_free_heap() -> bool:
    """Give the free pages of every malloc arena back to the system (`malloc_trim(0)`;
    40-100 ms after a fragment of the shipped model). Returns whether any memory was
    released; False also where there is no glibc."""
    libc = _glibc()
    return bool(libc is not None and libc.malloc_trim(0) == 1)


def peak_rss_mb() -> float:
    """The process's peak resident memory so far, MiB."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports KiB, macOS bytes.
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0
