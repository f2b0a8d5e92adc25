"""Timing helper shared by the benchmark scripts (run as ``python benchmarks/bench_*.py``)."""
from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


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


def package_at(rev: str, sub: str):
    """``env3d_torch/<sub>`` as of git revision ``rev``, imported as ``env3d_torch.<sub>_<rev>`` from a
    temporary copy (its relative imports use the current rest of the package), so a benchmark can
    time the former code of one stage in the same run as the current one."""
    import importlib.util
    import subprocess
    import tempfile

    d = pathlib.Path(tempfile.mkdtemp()) / sub
    d.mkdir()
    names = subprocess.run(["git", "ls-tree", "--name-only", f"{rev}:env3d_torch/{sub}"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()
    for n in names:
        if n.endswith(".py"):
            txt = subprocess.run(["git", "show", f"{rev}:env3d_torch/{sub}/{n}"], cwd=ROOT, capture_output=True,
                                 text=True, check=True).stdout
            (d / n).write_text(txt)
    name = f"env3d_torch.{sub}_{rev}"
    spec = importlib.util.spec_from_file_location(name, d / "__init__.py", submodule_search_locations=[str(d)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
