"""Hand freed heap memory back to the operating system (glibc ``malloc_trim``), for long-running daemons.

Why: the one-hour soak saw the robot agent's RSS climb ~1.4 MB a scan. Running the same scans in one
process and then calling ``malloc_trim(0)`` gave back 12 of the 14 MB gained: the memory had been freed
(MuJoCo, OpenCV and numpy buffers of each exam) but glibc keeps free chunks inside its arenas unless they
sit at the very top of the heap, so RSS only ever rises. Both deployables (server and agent) run for
months, so each trims now and then: the agent after a plan (off the control loop), the server on a timer.
On a libc without ``malloc_trim`` (musl, macOS) this is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path


@lru_cache(maxsize=1)
def _malloc_trim() -> Callable[[int], int] | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    trim = getattr(libc, "malloc_trim", None)
    if trim is None:
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim  # type: ignore[no-any-return]


def release_free_heap() -> bool:
    """Return free heap pages to the OS; True if glibc released any, False if none or not glibc."""
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False


class HeapTrimmer:
    """Calls :func:`release_free_heap` at most once every ``interval_s`` (None: never).

    A trim walks the heap (milliseconds for a few hundred MB), so it is done after units of work, not in
    hot paths, and rate-limited so a burst of tiny plans does not pay it every time.
    """

    def __init__(self, interval_s: float | None, clock: Callable[[], float] = time.monotonic) -> None:
        self.interval_s = interval_s
        self._clock = clock
        self._last: float | None = None
        self.trims = 0

    def maybe_trim(self) -> bool:
        """Trim if the interval has passed since the last trim; True if a trim ran."""
        if self.interval_s is None:
            return False
        now = self._clock()
        if self._last is not None and now - self._last < self.interval_s:
            return False
        self._last = now
        self.trims += 1
        release_free_heap()
        return True


def resident_kb(pid: int | str = "self") -> int | None:
    """A process's resident set (``VmRSS``, kB) from /proc; None when it is gone or reports none. The one
    reader behind the soak's process-tree figure and the agent-memory bench's own."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None
