"""Keeping glibc from handing freed memory back to the kernel in array-heavy worker processes.

Why: a renderer allocates and frees arrays of a few MiB per item (a z20 tile's 65k rays, colours, noise).
glibc's dynamic thresholds serve allocations of that size with ``mmap`` or give the heap's free top back
with ``brk``, so every item faults its pages in again: measured on the 2-core machine, 160 aerial tiles and
200 frames in two worker processes spent 2.0 s in the kernel, and 0.6 s with the thresholds fixed high.
The cost is memory: a process keeps its peak heap until it exits.
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 2**20  # glibc's largest (DEFAULT_MMAP_THRESHOLD_MAX on 64-bit)
TRIM_THRESHOLD = 2**30


def hold_freed_memory() -> bool:
    """Fix glibc's mmap threshold at 32 MiB and its trim threshold at 1 GiB for this process (and the
    processes it forks afterwards). Returns whether both settings took; False off glibc (nothing is changed
    there). Safe to call more than once."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    mmap_ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    return mmap_ok and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
