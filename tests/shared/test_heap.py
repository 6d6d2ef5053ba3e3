"""shared/heap.py: freed heap pages go back to the OS (glibc), and the trimmer is rate-limited."""

from __future__ import annotations

import ctypes

from shared.heap import HeapTrimmer, _malloc_trim, release_free_heap


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS"))


def test_release_gives_freed_small_allocations_back() -> None:
    """Many small buffers (below mmap's threshold, so inside the heap) freed except every 100th: glibc
    cannot shrink the heap past the survivors on its own; malloc_trim hands the free pages back."""
    assert _malloc_trim() is not None  # this machine's libc is glibc: the trim must be real here
    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
    blocks = [libc.malloc(64 * 1024 - 64) for _ in range(3000)]  # ~190 MB of heap chunks, touched
    for b in blocks:
        libc.memset(b, 1, 64 * 1024 - 64)
    keep = blocks[::100]
    for b in blocks:
        if b not in keep:
            libc.free(b)
    before = _rss_kb()
    assert release_free_heap()
    after = _rss_kb()
    for b in keep:
        libc.free(b)
    assert before - after > 100 * 1024, (before, after)  # over 100 MB of the ~185 MB freed came back


def test_trimmer_runs_at_most_once_per_interval() -> None:
    now = [0.0]
    trimmer = HeapTrimmer(10.0, clock=lambda: now[0])
    assert trimmer.maybe_trim() and trimmer.trims == 1
    now[0] = 9.9
    assert not trimmer.maybe_trim()
    now[0] = 10.0
    assert trimmer.maybe_trim() and trimmer.trims == 2
    off = HeapTrimmer(None)
    assert not off.maybe_trim() and off.trims == 0
