"""Keep freed large blocks in the process heap, so that training does not page-fault.

glibc serves every allocation above its mmap threshold (at most 32 MB when left dynamic) with
a fresh mmap and returns it to the kernel on free; the next allocation of the same size then
touches new pages, one fault per 4 KiB.  An update pass's activations at 20 robots are
tensors of rows x robots x hidden (the target rows; before `model.batched_hop` used matrix
products, the radio attention too), over that size.  Measured at 20/10, 24 envs x 64 steps,
chunks of 480 env-steps, one thread, one update epoch: 12M page faults and 18-19 s of its
46 s of CPU in the kernel before that change, 2.4M and 3.3 s of 8.7 s after it, none with
the thresholds raised (`hrmr bench train --compare-allocator`).  Raising the mmap and trim
thresholds keeps those blocks in the heap for reuse; the process keeps its peak memory
instead of giving it back.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
THRESHOLD = 1 << 30
"""blocks up to 1 GiB come from the heap and stay there when freed"""
OPT_OUT = "HRMR_GLIBC_MALLOC"
"""set this environment variable (to anything) to keep glibc's defaults, e.g. to measure them"""

_applied: bool | None = None


def reuse_freed_blocks() -> bool:
    """Apply the thresholds once per process; False where the C library has no `mallopt`
    (not glibc) or the opt-out variable is set."""
    global _applied
    if _applied is None:
        _applied = False
        name = ctypes.util.find_library("c")
        if not os.environ.get(OPT_OUT) and name:
            mallopt = getattr(ctypes.CDLL(name), "mallopt", None)
            if mallopt is not None:
                _applied = bool(mallopt(_M_MMAP_THRESHOLD, THRESHOLD)) and bool(
                    mallopt(_M_TRIM_THRESHOLD, THRESHOLD))
    return _applied
