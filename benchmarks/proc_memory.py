"""Process memory readings for the benchmarks (Linux): /proc/self/status fields and a high-water-mark reset,
so a benchmark can report what one call adds to the resident set."""

from __future__ import annotations

import contextlib
import ctypes
import gc
from pathlib import Path


def status_kib(field: str) -> int | None:
    """A /proc/self/status field (``VmRSS``, ``VmHWM``, ...) in KiB; None where there is no such file."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def reset_high_water() -> bool:
    """Free what Python and malloc hold (``malloc_trim(0)``), then reset VmHWM to the current RSS through
    /proc/self/clear_refs; False where VmHWM cannot be reset."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True
