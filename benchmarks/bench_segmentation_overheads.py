"""Per-call overheads of ``env3d_torch.segment`` on one 640x480 frame: the compiled block
statistics against the eager ones, the compile tiering, and the heap setting
(``ENV3D_MALLOC_TUNE``), each in its own process (a process-wide setting cannot be undone).

Frame: the ``segmentation_scene`` check's frame when ``../shared/checks`` is there, otherwise the
synthetic kitchen-near preset. Prints a table and writes ``benchmarks/results/segmentation_overheads.json``.

    .venv/bin/python benchmarks/bench_segmentation_overheads.py [--calls 15] [--pairs 3]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]

CHILD = r"""
import json, pathlib, resource, sys, time
import numpy as np, torch
sys.path.insert(0, {root!r})
import env3d_torch
from env3d_torch import Frames, segment
mode, calls = {mode!r}, {calls}
checks = pathlib.Path({root!r}) / ".." / "shared" / "checks"
if (checks / "common.py").exists():
    sys.path.insert(0, str(checks))
    from common import cylinder_scene
    z, K, _, _ = cylinder_scene(np.random.default_rng(1), cyls=[(-0.25, 1.3, 0.05, 0.5), (0.35, 1.7, 0.035, 0.5)])
    fr = Frames.from_depth(z[None], K[None])
else:
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise
    r = render(make_preset("kitchen", "near", seed=0), H=480, W=640)
    fr = r.frames(depth=structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points))
out = {{}}
if mode == "cells":
    from env3d_torch.camera import unproject
    from env3d_torch.segmentation.cells import cell_prefix
    P = (unproject(fr) * fr.valid).detach()
    for c in (False, True):
        cell_prefix(P, fr.valid, 10, compile=c)
        ts = []
        for _ in range(calls):
            t0 = time.perf_counter(); cell_prefix(P, fr.valid, 10, compile=c); ts.append(time.perf_counter() - t0)
        out["compiled" if c else "eager"] = float(np.median(ts)) * 1e3
elif mode == "tiering":
    ts = []
    for _ in range(5):
        t0 = time.perf_counter(); segment(fr); ts.append((time.perf_counter() - t0) * 1e3)
    out["first_calls_ms"] = ts
else:
    for _ in range(4):
        segment(fr)
    ts = []
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    for _ in range(calls):
        t0 = time.perf_counter(); segment(fr); ts.append((time.perf_counter() - t0) * 1e3)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    out = {{"wall_min": min(ts), "wall_median": float(np.median(ts)), "wall_max": max(ts),
           "minor_faults": (r1.ru_minflt - r0.ru_minflt) / calls,
           "sys_ms": (r1.ru_stime - r0.ru_stime) / calls * 1e3, "user_ms": (r1.ru_utime - r0.ru_utime) / calls * 1e3}}
print(json.dumps(out))
"""


def run(mode: str, calls: int, env_extra: dict) -> dict:
    env = dict(os.environ)
    env.update(env_extra)
    p = subprocess.run([sys.executable, "-c", CHILD.format(root=str(ROOT), mode=mode, calls=calls)],
                       capture_output=True, text=True, env=env, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=15)
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "segmentation_overheads.json"))
    A = ap.parse_args()
    res = {"cells": run("cells", A.calls, {}), "tiering": run("tiering", A.calls, {}), "pairs": []}
    print(f"block statistics at 640x480, median ms: eager {res['cells']['eager']:.2f}, compiled {res['cells']['compiled']:.2f}")
    print("segment() with compile=None, first 5 calls (ms):", " ".join(f"{t:.0f}" for t in res["tiering"]["first_calls_ms"]))
    variants = {"default": {}, "malloc_untuned": {"ENV3D_MALLOC_TUNE": "0"}}
    print(f"{'variant':16s} {'wall min':>9s} {'median':>8s} {'max':>8s} {'faults':>8s} {'sys ms':>7s} {'user ms':>8s}")
    for _ in range(A.pairs):  # alternating: the machine's speed drifts
        row = {}
        for name, env in variants.items():
            r = run("calls", A.calls, env)
            row[name] = r
            print(f"{name:16s} {r['wall_min']:9.1f} {r['wall_median']:8.1f} {r['wall_max']:8.1f} {r['minor_faults']:8.0f} {r['sys_ms']:7.2f} {r['user_ms']:8.1f}")
        res["pairs"].append(row)
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(res, indent=1))
    print("wrote", A.out)


if __name__ == "__main__":
    main()
