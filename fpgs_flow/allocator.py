"""The C allocator's behaviour, set explicitly for every process that runs
tasks (docs/engine.md "Memory allocator").

glibc's malloc serves a request of at least its mmap threshold with a
mapping of its own, unmapped again when freed, and gives the top of its heap
back to the kernel once more than its trim threshold of it is free; memory
given back is faulted in again, page by page, when next used. dask's nanny
starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``, which also freezes the
mmap threshold at its 128 KiB start: every temporary of 128 KiB or more (an
image, a per-Gaussian column, a tensor of a training step) was mapped,
faulted in and unmapped again, and a quarter of a run's CPU time went to the
kernel. Here both thresholds are fixed high, so the temporaries of one view
or step reuse the pages of the one before; a task gives its free memory back
when it ends (:func:`release`), so an idle worker does not keep its peak.
"""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Mapping

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
#: requests below this come from the heap and go back to it when freed
MMAP_THRESHOLD = 64 << 20
#: free memory at the top of the heap kept for reuse, at most: what a
#: task's temporaries may swing by without being faulted in again
TRIM_THRESHOLD = 128 << 20
#: one heap for every thread: a task runs in a thread of its worker, and
#: glibc unmaps a per-thread heap (64 MiB each) as soon as it empties, so
#: buffers that overflowed one were faulted in again every time
ARENA_MAX = 1
#: the same settings for a process that is yet to start (glibc reads them
#: at start-up): the environment of a LocalCluster's workers
ENVIRON = {"MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD), "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD),
           "MALLOC_ARENA_MAX": str(ARENA_MAX)}


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt, libc.malloc_trim  # noqa: B018 (absent from other C libraries: musl)
    except (OSError, AttributeError):
        return None
    return libc


def apply() -> bool:
    """Set the thresholds in this running process; False where the C
    library is not glibc (the settings are glibc's)."""
    libc = _glibc()
    if libc is None:
        return False
    # the arena count binds only threads that have no heap yet: hence early
    settings = ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_ARENA_MAX, ARENA_MAX))
    return all([libc.mallopt(option, value) == 1 for option, value in settings])


def release() -> None:
    """Give the free memory of every heap back to the kernel (after a task)."""
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


def spawn_environ(base: Mapping[str, object]) -> dict[str, object]:
    """``base`` (dask's ``distributed.nanny.pre-spawn-environ``) with these
    settings in place of dask's own."""
    return {**base, **ENVIRON}
