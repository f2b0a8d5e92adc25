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
