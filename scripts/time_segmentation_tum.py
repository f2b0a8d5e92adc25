"""CPU and wall time of ``segment()`` per frame on real Kinect frames (TUM fr1_rpy) and on the scene-check frame.

A/B against another checkout: ``--repo /tmp/segbase`` imports ``env3d_torch`` from there (run the
two alternately, same minutes: the shared machine's speed drifts). ``time.process_time`` of the
process (``segment()`` runs one torch thread) and the wall time, median and min of ``--reps`` calls after one warm-up call; also the segment count and the labelled share. Writes
``benchmarks/results/time_segmentation_tum.json`` (or ``--out``).

    .venv/bin/python scripts/time_segmentation_tum.py [--repo DIR] [--reps 5] [--frames 0,15,30,45,200] [--set mode=planes] [--stages] [--workers 2]

``--workers N``: also the TUM frames as one batch, in the calling process and with ``workers=N``,
in alternating rounds: wall ms per frame (the worker processes' CPU time is not the caller's).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from _overrides import add_set_argument, parse_sets  # noqa: E402  (scripts/, the running script's folder)

a = argparse.ArgumentParser()
a.add_argument("--repo", default=str(pathlib.Path(__file__).resolve().parents[1]))
a.add_argument("--reps", type=int, default=5)
a.add_argument("--frames", default="0,15,30,45,200")
a.add_argument("--out", default=None)
a.add_argument("--stages", action="store_true", help="also the median wall ms of every GRG stage (meta['times_ms']) and of the description")
a.add_argument("--workers", type=int, default=0, help="also time the TUM frames as one batch in the caller and with workers=N (wall)")
add_set_argument(a)
A = a.parse_args()
KW = parse_sets(A.set)
sys.path.insert(0, A.repo)
import env3d_torch as m  # noqa: E402
from PIL import Image  # noqa: E402

if not m.__file__.startswith(str(pathlib.Path(A.repo).resolve())):
    raise SystemExit(f"env3d_torch imported from {m.__file__}, not {A.repo}")
root = m.data_root() / "tum_fr1_rpy"
if not root.exists():
    raise SystemExit(f"no TUM data at {root}")
lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
frames = []
sys.path.insert(1, str(pathlib.Path(__file__).resolve().parents[2] / "shared" / "checks"))
try:  # the scene-check frame (the check's own scene generator)
    from common import cylinder_scene  # noqa: E402

    z, Kc, _, _ = cylinder_scene(np.random.default_rng(1), cyls=[(-0.25, 1.3, 0.05, 0.5), (0.35, 1.7, 0.035, 0.5)])
    frames.append(("scene_check", m.Frames.from_depth(z[None], Kc[None])))
except Exception:  # pragma: no cover - checks folder absent
    pass
for i in (int(x) for x in A.frames.split(",")):
    z = np.asarray(Image.open(root / lines[i][1]), np.float32) / 5000.0
    frames.append((f"tum{i}", m.Frames.from_depth(z[None], K[None])))
rows = {}
print(f"{'frame':12s} {'cpu ms med':>10s} {'min':>6s} {'wall ms med':>11s} {'min':>6s} {'segments':>8s} {'labelled':>8s}")
for name, fr in frames:
    m.segment(fr, **KW)
    ts, tw, stg = [], [], {}
    for _ in range(A.reps):
        t, t_w = time.process_time(), time.perf_counter()
        out = m.segment(fr, **KW)[0]
        ts.append(time.process_time() - t)
        tw.append(time.perf_counter() - t_w)
        for k, v in out.meta.get("times_ms", {}).items():
            stg.setdefault(k, []).append(v)
        stg.setdefault("describe", []).append(out.meta["time_ms"]["describe"])
    lab = out.labels
    rows[name] = {"cpu_ms_median": float(np.median(ts) * 1e3), "cpu_ms_min": float(min(ts) * 1e3),
                  "wall_ms_median": float(np.median(tw) * 1e3), "wall_ms_min": float(min(tw) * 1e3),
                  "segments": len(out.segments), "labelled": float((lab >= 0).float().mean()),
                  "stage_wall_ms_median": {k: float(np.median(v)) for k, v in stg.items()}}
    r = rows[name]
    print(f"{name:12s} {r['cpu_ms_median']:10.0f} {r['cpu_ms_min']:6.0f} {r['wall_ms_median']:11.0f} {r['wall_ms_min']:6.0f} "
          f"{r['segments']:8d} {r['labelled']:8.3f}", flush=True)
    if A.stages:
        print("    " + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_wall_ms_median"].items()), flush=True)
batch = {}
if A.workers:
    tum = [fr for name, fr in frames if name.startswith("tum")]
    fb = m.Frames.cat(tum)
    m.segment(fb, **KW)
    m.segment(fb, **KW, workers=A.workers)  # forks the worker pool once
    w_in, w_w = [], []
    for _ in range(A.reps):
        t = time.perf_counter()
        m.segment(fb, **KW)
        w_in.append((time.perf_counter() - t) / len(tum))
        t = time.perf_counter()
        m.segment(fb, **KW, workers=A.workers)
        w_w.append((time.perf_counter() - t) / len(tum))
    batch = {"frames": len(tum), "workers": A.workers, "wall_ms_per_frame_caller": float(np.median(w_in) * 1e3),
             "wall_ms_per_frame_workers": float(np.median(w_w) * 1e3)}
    print(f"batch of {len(tum)} TUM frames, wall ms per frame: in the caller {batch['wall_ms_per_frame_caller']:.0f}, "
          f"workers={A.workers} {batch['wall_ms_per_frame_workers']:.0f}", flush=True)
out = pathlib.Path(A.out) if A.out else pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "time_segmentation_tum.json"
out.parent.mkdir(parents=True, exist_ok=True)
out.write_text(json.dumps({"repo": A.repo, "reps": A.reps, "overrides": KW, "rows": rows, "batch": batch}, indent=1))
print("wrote", out)
