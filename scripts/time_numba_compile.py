"""Cost of the numba kernels' compilation (``env3d_torch/segmentation/rings.py``, ``fits_jit.py``):
wall time of the first and second ``segment()`` call in a fresh process, once with an empty numba
cache (``NUMBA_CACHE_DIR`` a new temporary folder: a cold install) and then again with the cache
that run wrote (every later process), and with ``ENV3D_NUMBA=0`` for comparison. The frame is the
kitchen-near synthetic preset (640x480). Writes ``benchmarks/results/numba_compile.json`` with ``--out``.

    .venv/bin/python scripts/time_numba_compile.py [--out PATH]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

CHILD = r"""
import time, torch
t0 = time.perf_counter()
import env3d_torch
from env3d_torch.data.synthetic import make_preset, render, structured_light_noise
r = render(make_preset("kitchen", "near", seed=0), H=480, W=640)
fr = r.frames(depth=structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points), color=False)
ts = []
for _ in range(2):
    t = time.perf_counter(); env3d_torch.segment(fr, compile=False); ts.append(time.perf_counter() - t)
print(ts[0], ts[1])
"""


def run(env: dict) -> tuple[float, float]:
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, check=True,
                         cwd=str(pathlib.Path(__file__).resolve().parents[1]))
    a, b = out.stdout.split()[-2:]
    return float(a), float(b)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    A = ap.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        rows["numba, empty cache"] = run(env)
        rows["numba, cached"] = run(env)
    rows["ENV3D_NUMBA=0"] = run(dict(os.environ, ENV3D_NUMBA="0"))
    print(f"{'process':22s} {'1st call s':>10s} {'2nd call s':>10s}")
    for k, (a, b) in rows.items():
        print(f"{k:22s} {a:10.2f} {b:10.2f}")
    if A.out:
        pathlib.Path(A.out).write_text(json.dumps({k: {"first_s": a, "second_s": b} for k, (a, b) in rows.items()}, indent=1))


if __name__ == "__main__":
    main()
