"""Heap settings for a one-shot image command (`acr estimate changes`): freed memory is kept for reuse.

glibc's malloc hands image-sized blocks back to the kernel as soon as they are freed (mmap'ed
blocks are unmapped, the top of a heap is trimmed) and gives every thread an arena of its own.
A command that makes and drops hundreds of image-sized arrays in a few seconds then page-faults
and zeroes the same memory again and again: on this 2-core machine that was a third of the
command's CPU time, in the kernel (benchmarks: estimation/changes/README.md, Time). A process
that ends within seconds has no use for giving memory back: one arena, no trimming, mmap only
for blocks above glibc's largest threshold. Nothing is computed differently.
"""
from __future__ import annotations

import ctypes
import logging
import sys
from typing import Final

log = logging.getLogger(__name__)

# mallopt parameters (glibc's malloc.h).
M_TRIM_THRESHOLD: Final = -1
M_MMAP_THRESHOLD: Final = -3
M_ARENA_MAX: Final = -8
# Blocks above this are still mmap'ed: the largest threshold glibc accepts on 64-bit
# (HEAP_MAX_SIZE / 2); a 1920 x 1280 x 3 float32 image is 29.5 MiB.
MMAP_THRESHOLD_BYTES: Final = 32 * 1024 * 1024
# Free memory at the top of the heap kept up to this (the command's peak is ~0.5 GiB at 1920 px).
TRIM_THRESHOLD_BYTES: Final = 1 << 30


def keep_freed_memory() -> bool:
    """Set the heap up for a short command (see the module); False where the C library is not
    glibc (nothing changed then)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    done = [mallopt(p, v) == 1 for p, v in ((M_ARENA_MAX, 1), (M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
                                            (M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))]
    if not all(done):
        log.debug("mallopt refused some heap settings: %s", done)
    return all(done)
