"""Frame-parallel worker processes for batched CPU stages (``segment(..., workers=N)``).

The per-frame stages of the segmentation are many small operations whose Python glue holds the
GIL, so threads would wait on each other; processes run frames truly in parallel. Frames are independent (every random draw is seeded per frame), so the results are the
same as one frame after another.

* **One persistent pool per size**, forked at its first use (Linux ``fork``: the children inherit
  the imported modules and compiled numba kernels, and the calling script needs no ``__main__``
  guard, which ``spawn`` would). Its processes start with one torch thread, set *before* any torch
  op: a forked child that enters the OpenMP pool its parent had started hangs (seen on this machine).
* **OpenCV's thread pool does not survive a fork** either (``cv2.setNumThreads`` in a child hangs,
  seen on this machine): the pool is forked while OpenCV runs single-threaded in the parent, and
  the parent's OpenCV thread count is restored afterwards.
* **The calling process works too**: the workers take frames from the end of the batch, the
  caller from its start, until they meet (:func:`run_parts`).
* **Transfer** in both directions is one ``pickle`` of NumPy arrays: tensors are converted to
  arrays and back (with their dtype; large int64 arrays such as label images travel in the
  narrowest integer type that holds them): one pickle per frame each way (~4 MB of inputs at
  640x480), not one shared-memory file per small tensor.

Where ``fork`` is not available, off the main thread, where an input carries gradients, or off
the CPU, the caller runs every frame itself (:func:`parallel_available`).
"""
from __future__ import annotations

import atexit
import io
import multiprocessing as mp
import os
import pickle
import sys
import threading
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch

__all__ = ["parallel_available", "resolve_workers", "run_parts", "dumps", "loads"]

_POOLS: dict[int, ProcessPoolExecutor] = {}


def parallel_available() -> bool:
    """Can frames run in forked worker processes here: Linux with the ``fork`` start method, and
    called from the main thread (a fork from another thread, while the main thread may hold a lock
    the child would need, is not risked; e.g. the pipeline segments on a worker thread)?"""
    return (sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods()
            and threading.current_thread() is threading.main_thread())


def resolve_workers(workers: int, batch: int) -> int:
    """Processes for a batch of ``batch`` frames: ``workers`` (0 = one per CPU core), at most the
    batch size, at least 1."""
    n = (os.cpu_count() or 1) if workers == 0 else int(workers)
    return max(1, min(n, int(batch)))


def _tensor_from(a: np.ndarray, dtype: str) -> torch.Tensor:
    t = torch.from_numpy(a)
    return t if str(t.dtype) == dtype else t.to(getattr(torch, dtype.split(".")[-1]))


class _Pickler(pickle.Pickler):
    """Pickles tensors as NumPy arrays of their data (a view pickles only its own elements)."""

    def reducer_override(self, obj):
        if isinstance(obj, torch.Tensor):
            t = obj.detach().cpu()
            if t.dtype in (torch.bfloat16, torch.float16):
                return _tensor_from, (t.float().numpy(), str(t.dtype))
            a = t.numpy()
            if a.dtype == np.int64 and a.size > 4096:  # label images: the narrowest integer type that holds them
                lo, hi = (int(a.min()), int(a.max())) if a.size else (0, 0)
                for nt in (np.int16, np.int32):
                    if np.iinfo(nt).min <= lo and hi <= np.iinfo(nt).max:
                        return _tensor_from, (a.astype(nt), str(t.dtype))
            return _tensor_from, (a if a.flags.c_contiguous else a.copy(), str(t.dtype))  # (0-d stays 0-d)
        return NotImplemented


def dumps(obj) -> bytes:
    """``pickle`` of ``obj`` with its tensors as NumPy arrays (protocol 5)."""
    buf = io.BytesIO()
    _Pickler(buf, protocol=5).dump(obj)
    return buf.getvalue()


def loads(b: bytes):
    """Inverse of :func:`dumps`: the tensors come back as CPU tensors of their dtype."""
    return pickle.loads(b)


def _init() -> None:
    torch.set_num_threads(1)  # before any torch op in the child (see the module doc)


def _call(fn, payload: bytes) -> bytes:
    args, kwargs = loads(payload)
    return dumps(fn(*args, **kwargs))


def _pool(n: int) -> ProcessPoolExecutor:
    """The persistent pool of ``n`` processes, forked now if there is none (or it broke)."""
    ex = _POOLS.get(n)
    if ex is not None and not getattr(ex, "_broken", False):
        return ex
    try:
        import cv2
    except Exception:  # pragma: no cover - OpenCV is a dependency
        cv2 = None
    old = cv2.getNumThreads() if cv2 is not None else None
    if cv2 is not None:
        cv2.setNumThreads(1)
    try:
        ex = ProcessPoolExecutor(n, mp_context=mp.get_context("fork"), initializer=_init)
        ex.submit(int, 0).result()  # fork every process now, while OpenCV is single-threaded
    finally:
        if cv2 is not None:
            cv2.setNumThreads(old)
    _POOLS[n] = ex
    return ex


@atexit.register
def _shutdown() -> None:
    for ex in _POOLS.values():
        ex.shutdown(wait=False, cancel_futures=True)
    _POOLS.clear()


def run_parts(fn, parts: list[tuple[tuple, dict]], workers: int) -> list:
    """``[fn(*a, **k) for a, k in parts]`` on the calling process and ``workers - 1`` forked worker
    processes at the same time; ``fn`` must be a module-level function, arguments and results
    travel by :func:`dumps`, exceptions of a part are raised here.

    Balanced by stealing: every part but the first is queued for the workers, last part first;
    the caller runs part 0, then parts 1, 2, ... as long as it can still withdraw them from the
    queue (``Future.cancel``), so caller and workers meet in the middle whichever is faster."""
    if workers <= 1 or len(parts) <= 1:
        return [fn(*a, **k) for a, k in parts]
    ex = _pool(workers - 1)
    futs = {j: ex.submit(_call, fn, dumps(parts[j])) for j in range(len(parts) - 1, 0, -1)}
    out = [fn(*parts[0][0], **parts[0][1])]
    j = 1
    while j < len(parts) and futs[j].cancel():  # not started by a worker: the caller takes it
        out.append(fn(*parts[j][0], **parts[j][1]))
        j += 1
    return out + [loads(futs[i].result()) for i in range(j, len(parts))]
