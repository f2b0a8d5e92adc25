"""Keep freed image-sized buffers in the C heap (glibc ``mallopt``), once per process.

Every stage allocates and frees many image-sized tensors (0.3-2.5 MB at 640x480). With glibc's
defaults such blocks are mapped and unmapped on every allocation, and each first touch of a page
faults: ~3500 minor page faults per ``segment()`` call of a 640x480 frame, ~4 ms of kernel time on
the development VM. Raising the mmap threshold to 32 MB (glibc's own upper limit for its dynamic
threshold) and the trim threshold to 128 MB lets these buffers be reused from the heap
(measured: 3482 -> 0 faults per call, 8.3 -> 4.6 ms system time per call).

It is a process-wide setting, so it is applied lazily by the first call of a stage that benefits
(not on import), only with glibc, and not at all with ``ENV3D_MALLOC_TUNE=0``. The cost is that
the process keeps up to 128 MB of freed memory per heap instead of returning it to the system.
"""
from __future__ import annotations

import os

__all__ = ["tune_malloc"]

_DONE = False
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3


def tune_malloc() -> bool:
    """Apply the heap settings once per process; returns whether they are in effect."""
    global _DONE
    if _DONE:
        return True
    if os.environ.get("ENV3D_MALLOC_TUNE", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    try:
        import ctypes
        import ctypes.util

        name = ctypes.util.find_library("c")
        if not name:
            return False
        libc = ctypes.CDLL(name)
        if not hasattr(libc, "mallopt") or not hasattr(libc, "gnu_get_libc_version"):
            return False  # not glibc
        ok = libc.mallopt(M_MMAP_THRESHOLD, 32 << 20) == 1 and libc.mallopt(M_TRIM_THRESHOLD, 128 << 20) == 1
    except Exception:  # pragma: no cover - exotic platforms
        return False
    _DONE = bool(ok)
    return _DONE
