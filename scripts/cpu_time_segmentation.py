"""CPU time of ``env3d_torch.segment`` per frame (median of repeated runs, ``time.process_time``, one
torch thread; the minimum too) on three frames: the ``segmentation_scene`` check frame (seed 1), the kitchen-near
synthetic preset (640x480, structured-light noise) and ABW image 4 (512x512).

Run it in two checkouts (e.g. a ``git worktree`` of an older commit) alternately to compare
changes on the shared machine (it imports ``env3d_torch`` from the current directory, so this copy
of the script can be run from the other checkout's root); writes ``benchmarks/results/cpu_time_segmentation.json`` when
``--out`` is given.

    .venv/bin/python scripts/cpu_time_segmentation.py [--reps 7] [--stages] [--out PATH]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path.cwd()
sys.path.insert(0, str(ROOT))


def frames():
    import env3d_torch
    from env3d_torch import Frames
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    out = {}
    checks = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "checks"
    if (checks / "common.py").exists():
        sys.path.insert(0, str(checks))
        from common import cylinder_scene  # noqa: E402

        rng = np.random.default_rng(1)
        z, K, _, _ = cylinder_scene(rng, cyls=[(-0.25, 1.3, 0.05, 0.5), (0.35, 1.7, 0.035, 0.5)])
        out["scene_check"] = Frames.from_depth(torch.from_numpy(z[None]).float(), torch.from_numpy(K[None]).float())
    r = render(make_preset("kitchen", "near", seed=0), H=480, W=640)
    out["kitchen_near"] = r.frames(depth=structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points))
    abw = env3d_torch.data_root() / "abw"
    if (abw / "abw.test.4.range").exists():
        from PIL import Image

        R = np.array(Image.open(abw / "abw.test.4.range")).astype(np.float64)
        z = np.where(R > 0, (R / 0.791686 + 771.016866) / 1000.0, 0.0).astype(np.float32)
        K = np.array([[1586.072821, 0, 255], [0, 1.4508 * 1586.072821, 255], [0, 0, 1]], np.float32)
        out["abw4"] = Frames.from_depth(torch.from_numpy(z[None]), torch.from_numpy(K[None]))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--out", default=None)
    ap.add_argument("--stages", action="store_true", help="also the median wall ms of every GRG stage (meta['times_ms'])")
    A = ap.parse_args()
    from env3d_torch import segment

    res, mins, stages = {}, {}, {}
    for name, fr in frames().items():
        for _ in range(2):
            segment(fr)
        ts, st = [], {}
        for _ in range(A.reps):
            t0 = time.process_time()
            o = segment(fr)[0]
            ts.append(time.process_time() - t0)
            for k, v in o.meta.get("times_ms", {}).items():
                st.setdefault(k, []).append(v)
        res[name] = statistics.median(ts) * 1e3
        mins[name] = min(ts) * 1e3
        stages[name] = {k: statistics.median(v) for k, v in st.items()}
    print(" | ".join(f"{k} {v:.0f} ms (min {mins[k]:.0f})" for k, v in res.items()))
    if A.stages:
        for name, st in stages.items():
            print(f"  {name}: " + ", ".join(f"{k} {v:.1f}" for k, v in st.items()))
    if A.out:
        pathlib.Path(A.out).write_text(json.dumps({"cpu_ms_median": res, "cpu_ms_min": mins, "stage_wall_ms_median": stages, "reps": A.reps}, indent=1))


if __name__ == "__main__":
    main()
