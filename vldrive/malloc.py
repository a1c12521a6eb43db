"""glibc's allocator told to keep the memory of freed tensors in the process.

Why: glibc serves every allocation above its mmap threshold (at most 32 MiB, however it
adapts) with a fresh ``mmap`` and gives it back with ``munmap`` on free. A training step
allocates and frees tensors that big on every step (the LiDAR backbone's activations at
batch 32: 32 × 96 × 60 × 60 bf16 is 22 MiB, their fp32 gradients 44 MiB), so each step maps
fresh pages and takes a page fault per 4 KiB page on first touch. With mmap off and trimming
off, freed chunks stay in the heap and later steps reuse them. ``bench/malloc.py`` (fresh
processes, interleaved, alone on the 2-core VM): the encoder stage's step 26,000 faults →
0 and ×1.05, the LM stage's 29,000 → 16,000 and ×1.04; a serving step (8 sessions) 6,000 → 0
but ×0.95, so `vldrive train` uses it and the server does not.

The cost: the process keeps its peak heap (it never shrinks back), and while freed chunks do
not yet fit torch's 64-byte-aligned requests the heap grows by some more of them before it
settles (`tests/test_malloc.py`: ~8 × 64 MiB buffers for one 64 MiB buffer reallocated; the
encoder stage's peak RSS 1,590 → 1,635 MiB).

``VLDRIVE_MALLOC=default`` leaves glibc as it is (for comparisons). Elsewhere than glibc on
Linux (musl, macOS) it does nothing and says so.
"""
from __future__ import annotations

import ctypes
import os
import sys

__all__ = ["keep_freed_memory", "state"]

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_TRIM_NEVER = 2 ** 31 - 1            # the largest int: the heap top is never given back

_state = "default"


def keep_freed_memory() -> bool:
    """No mmap for big chunks, no heap trimming, from now on in this process. True where it was
    applied (glibc), False where not (another libc, or ``VLDRIVE_MALLOC=default``). Idempotent;
    call it early, before the big allocations (tensors already mapped stay mapped)."""
    global _state
    if _state == "keep":
        return True
    if os.environ.get("VLDRIVE_MALLOC", "keep") == "default":
        _state = "default (VLDRIVE_MALLOC=default)"
        return False
    if not sys.platform.startswith("linux"):
        _state = f"default (not glibc: {sys.platform})"
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        _state = "default (no glibc mallopt)"
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    if mallopt(_M_MMAP_MAX, 0) != 1 or mallopt(_M_TRIM_THRESHOLD, _TRIM_NEVER) != 1:
        _state = "default (mallopt refused)"
        return False
    _state = "keep"
    return True


def state() -> str:
    """"keep" once :func:`keep_freed_memory` has applied, else "default (why)"."""
    return _state
