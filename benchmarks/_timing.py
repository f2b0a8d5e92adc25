"""Timing helper shared by the benchmark scripts (run as ``python benchmarks/bench_*.py``)."""
from __future__ import annotations

import time

import numpy as np


def median_time(f, n: int, warm: int = 1) -> float:
    """Median wall time of ``f()`` in seconds over ``n`` runs after ``warm`` warm-up calls."""
    for _ in range(warm):
        f()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def wall_cpu(f, n: int, warm: int = 1) -> tuple[float, float]:
    """Median wall and median process-CPU seconds (``time.process_time``, all threads) of ``f()``
    over ``n`` runs after ``warm`` warm-up calls."""
    for _ in range(warm):
        f()
    w, c = [], []
    for _ in range(n):
        c0, t0 = time.process_time(), time.perf_counter()
        f()
        w.append(time.perf_counter() - t0)
        c.append(time.process_time() - c0)
    return float(np.median(w)), float(np.median(c))
