"""Keep freed heap memory for reuse instead of handing it back to the OS after every step.

A training step on the CPU allocates and frees tens of MB of short-lived tensors (attention
weights, dropout masks, MLP activations). glibc serves large blocks with fresh `mmap`s and returns
them on free, so every step page-faults its working set in again: about 2,450 page faults per
step for CDT at batch 64 and context 20 on this project's machine, 250 with the settings below,
and a 6% shorter step (210 -> 198 ms, one process, 10 steps each). The cost is that the process
keeps its peak heap: the memory a step needs is needed again by the next one anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["reuse_freed_memory"]

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest allowed value on 64-bit systems
TRIM_THRESHOLD = 1 << 30


def reuse_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (Linux with glibc only; elsewhere
    nothing changes). True when both settings took effect."""
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):  # no libc found, or a libc without mallopt
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and \
        bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
