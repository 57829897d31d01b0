"""The process's heap, kept from growing with the length of a walk; its peak.

A run allocates and frees hundreds of MB of tensors per fragment, of sizes that change
with every fragment's voxels, from several threads. glibc's malloc keeps what is freed
for reuse: inside up to 8 arenas per core (one per thread that met contention), and, once
a large block has been freed, it raises its mmap threshold, so that later large tensors
come from the arenas too; the free space is not given back. With at most 2 arenas and
the free heap given back after every fragment, a looped walk's resident memory after
each fragment stays within a band (2026-12-25, AMD EPYC, 2 threads, the review
recording: RssAnon after the trim 459-528 MB per minute's median over 8 minutes), where
between trims the heap holds a further 250-450 MB that the fragment freed.

Both calls are glibc's (`mallopt`, `malloc_trim`); elsewhere (macOS, musl) they do
nothing and say so by returning False.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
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


def purge_rerun_heap_promptly() -> bool:
    """Have the Rerun SDK's allocator (a mimalloc linked into its bindings, with its own
    pages outside glibc's heap) give freed pages back at once, also those of threads that
    ended, rather than after a second or never. mimalloc reads these options when the
    bindings load, so this works only before `rerun` is first imported (returns whether
    it was in time); a value the user set in the environment is kept. The options are
    environment variables, so the .rrd writer's processes (`pipeline.record.rerun_writer`),
    started later, inherit them.

    On a looped walk (2026-12-25, AMD EPYC, the review recording) the process's anonymous
    memory outside glibc's heap rose 196 -> 311 MB over 8 minutes with rerun's defaults
    and stayed at 248-256 MB from minute 5 on with these (one run each).
    """
    if "rerun_bindings" in sys.modules:
        return False
    os.environ.setdefault("MIMALLOC_PURGE_DELAY", "0")
    os.environ.setdefault("MIMALLOC_ABANDONED_PAGE_PURGE", "1")
    return True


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
