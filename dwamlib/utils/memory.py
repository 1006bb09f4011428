"""Keeping a long data job's resident memory to what it holds.

Loading thousands of demonstration episodes one after another (each a few MB of arrays, freed
again when the dataset's small cache evicts it) fragments glibc's heap: after the first large
frees glibc raises its mmap threshold (up to 32 MB), so later episode arrays come from the heap
and their freed space is not returned. Measured on hold200 (``from_batcher`` on 12,000
demonstrated states, 0.74 GB of frames): 2.07 GB resident by default, 1.24 GB with the threshold
pinned at 128 KiB; on all 63,000 states the default reached 21 GB of a 24 GB machine.
"""

from __future__ import annotations

import ctypes
import sys

M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


def pin_mmap_threshold(nbytes: int = 128 * 1024) -> bool:
    """Serve every allocation above ``nbytes`` by mmap for the rest of the process (glibc's
    ``mallopt(M_MMAP_THRESHOLD)``; also stops the threshold's dynamic rise), so freed arrays go
    back to the system. Returns whether it applied (False off glibc)."""
    if not (isinstance(nbytes, int) and 0 < nbytes <= 32 * 1024 * 1024):
        raise ValueError(f"nbytes must be an integer in (0, 32 MiB], got {nbytes!r}")
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc (e.g. musl)
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, nbytes))
