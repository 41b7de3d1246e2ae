"""Keep freed CPU memory in the process's heap, so torch's large temporaries do not page-fault afresh (on by
default; ``LERFTOGO_KEEP_FREED_MEMORY=0`` turns it off). It changes no value: 600 seeded cpu-fast training steps
gave bit-identical losses and parameters with it on and glibc filling fresh blocks with garbage
(``MALLOC_PERTURB_=165``) as with it off.

torch has no caching allocator on the CPU: each render chunk and each training step allocates its large
temporaries (tens of MB: samples x hidden units) anew. glibc's malloc serves blocks that large with ``mmap``
and hands them back to the kernel on ``free``, so the next chunk touches every page of fresh memory for the
first time, one page fault per 4 KiB. Measured on six 128x96 orbit views of a cpu-fast model (2 cores):
2.1 M minor page faults by default, 0.24 M with :func:`keep_freed_memory`, and the views 25-30 % faster;
the peak resident memory grew 11 %.

It is glibc's documented ``mallopt``: no ``mmap`` for large blocks (``M_MMAP_MAX`` 0, so they come from the
heap and are reused) and the heap's free top kept up to ``trim_threshold`` bytes. Elsewhere (macOS, musl) it
does nothing.
"""

from __future__ import annotations

import ctypes
import os
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_applied = False


def keep_freed_memory(trim_threshold: int = 1 << 30) -> bool:
    """Tell glibc's malloc to serve and keep large blocks in the heap (unless ``LERFTOGO_KEEP_FREED_MEMORY=0``);
    True when it took effect (now or before)."""
    global _applied
    if _applied:
        return True
    if os.environ.get("LERFTOGO_KEEP_FREED_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # glibc's; musl has none
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, int(min(trim_threshold, 2**31 - 1))))
    return _applied
