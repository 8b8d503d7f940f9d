"""Host-allocator settings for training on the CPU.

glibc's ``malloc`` serves an allocation above ``M_MMAP_THRESHOLD`` (128 KiB at start, raised
as large blocks are freed) with a fresh memory mapping, and hands freed memory above
``M_TRIM_THRESHOLD`` at the top of its heap back to the system. A CPU training step allocates
and frees tensors of megabytes dozens of times (activations, logits, probabilities), and
every fresh mapping costs a page fault and the kernel's zeroing of each 4 KiB page it touches:
for the demo's (32, 152, 16, 16) logits a softmax-sized operation then costs several times its
arithmetic. Serving such blocks from the heap and keeping freed memory for the next step
removes that cost; the process keeps up to ``trim_threshold`` bytes of freed memory.

A user's own ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` environment settings
win; elsewhere than glibc this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

__all__ = ["retain_freed_memory"]

_M_TRIM_THRESHOLD = -1  # mallopt parameters, <malloc.h>
_M_MMAP_THRESHOLD = -3
# The largest mmap threshold glibc accepts on 64-bit systems (HEAP_MAX_SIZE / 2).
_MMAP_THRESHOLD_MAX = 32 << 20


@functools.cache
def retain_freed_memory(trim_threshold: int = 1 << 30) -> dict[str, bool]:
    """Let glibc reuse freed blocks of up to 32 MiB instead of mapping fresh pages each time.

    Called once per process (later calls return the first result); forked data-loader
    workers inherit the setting.

    Args:
        trim_threshold: bytes of free memory at the top of the heap kept for reuse.

    Returns:
        ``{"mmap_threshold": set, "trim_threshold": set}``: which settings were applied
        (False where the environment already sets one, or off glibc).
    """
    applied = {"mmap_threshold": False, "trim_threshold": False}
    if not sys.platform.startswith("linux"):
        return applied
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other C libraries without mallopt
        return applied
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    for key, param, value in (
        ("mmap_threshold", _M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX),
        ("trim_threshold", _M_TRIM_THRESHOLD, int(trim_threshold)),
    ):
        if f"MALLOC_{key.upper()}_" not in os.environ:
            applied[key] = bool(mallopt(param, value))
    return applied
