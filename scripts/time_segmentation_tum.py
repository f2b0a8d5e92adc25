"""CPU and wall time of ``segment()`` per frame on real Kinect frames (TUM fr1_rpy) and on the scene-check frame.

A/B against another checkout: ``--repo /tmp/segbase`` imports ``env3d_torch`` from there (run the
two alternately, same minutes: the shared machine's speed drifts). ``time.process_time`` of the
process (``segment()`` runs one torch thread) and the wall time, median and min of ``--reps`` calls after one warm-up call; also the segment count and the labelled share. Writes
``benchmarks/results/time_segmentation_tum.json`` (or ``--out``).

    .venv/bin/python scripts/time_segmentation_tum.py [--repo DIR] [--reps 5] [--frames 0,15,30,45,200] [--set mode=planes] [--stages] [--workers 2] [--subsample 1,2]

``--subsample 1,2``: every N-th row and column of every frame for each N given (K scaled alike;
``s_min`` and the other pixel counts are not scaled; frame ``tum0/2`` is frame 0 at N = 2, timed
right after ``tum0``). With several N, also the least-squares split of the TUM frames' wall time
into a part proportional to the pixel count and one proportional to the segment count
(``wall ms = a * pixels / (640*480) + b * segments``): how much of a frame is per-pixel work and
how much per-segment work; the same split of every stage's time goes into the JSON (and is printed
with ``--stages``).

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
a.add_argument("--subsample", default="1", help="comma-separated N: every N-th row and column of the frames (K scaled alike)")
add_set_argument(a)
A = a.parse_args()
try:
    SUBS = [int(x) for x in A.subsample.split(",")]
except ValueError:
    raise SystemExit(f"--subsample must be comma-separated integers, got {A.subsample!r}")
if not SUBS or min(SUBS) < 1 or len(set(SUBS)) < len(SUBS):
    raise SystemExit(f"--subsample values must be distinct and >= 1, got {A.subsample!r}")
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


def _sub(z: np.ndarray, K_: np.ndarray, n: int):
    """Every ``n``-th row and column; pixel u' = u / n, so fx, fy, cx, cy scale by 1/n."""
    if n == 1:
        return z, K_
    K2 = np.array(K_, np.float32, copy=True)
    K2[:2] /= n
    return np.ascontiguousarray(z[::n, ::n]), K2


sys.path.insert(1, str(pathlib.Path(__file__).resolve().parents[2] / "shared" / "checks"))
try:  # the scene-check frame (the check's own scene generator)
    from common import cylinder_scene  # noqa: E402

    z, Kc, _, _ = cylinder_scene(np.random.default_rng(1), cyls=[(-0.25, 1.3, 0.05, 0.5), (0.35, 1.7, 0.035, 0.5)])
    for n in SUBS:
        zs, Ks = _sub(z, Kc, n)
        frames.append(("scene_check" + (f"/{n}" if n > 1 else ""), m.Frames.from_depth(zs[None], Ks[None])))
except Exception:  # pragma: no cover - checks folder absent
    pass
for i in (int(x) for x in A.frames.split(",")):
    z = np.asarray(Image.open(root / lines[i][1]), np.float32) / 5000.0
    for n in SUBS:
        zs, Ks = _sub(z, K, n)
        frames.append((f"tum{i}" + (f"/{n}" if n > 1 else ""), m.Frames.from_depth(zs[None], Ks[None])))
rows = {}
print(f"{'frame':14s} {'cpu ms med':>10s} {'min':>6s} {'wall ms med':>11s} {'min':>6s} {'segments':>8s} {'labelled':>8s}")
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
    print(f"{name:14s} {r['cpu_ms_median']:10.0f} {r['cpu_ms_min']:6.0f} {r['wall_ms_median']:11.0f} {r['wall_ms_min']:6.0f} "
          f"{r['segments']:8d} {r['labelled']:8.3f}", flush=True)
    if A.stages:
        print("    " + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_wall_ms_median"].items()), flush=True)
fit = {}
if len(SUBS) > 1:  # one least-squares solve: the frame's wall time and every stage's, as columns
    tum_rows = [(r, fr) for (name, fr), r in zip(frames, rows.values()) if name.startswith("tum")]
    stages = list(tum_rows[0][0]["stage_wall_ms_median"])
    X = np.array([[fr.depth.shape[-2] * fr.depth.shape[-1] / (640 * 480), r["segments"]] for r, fr in tum_rows], np.float64)
    Y = np.array([[r["wall_ms_median"]] + [r["stage_wall_ms_median"].get(k, 0.0) for k in stages] for r, _ in tum_rows])
    C = np.linalg.lstsq(X, Y, rcond=None)[0]  # (2, 1 + stages)
    fit = {"ms_per_640x480_pixels": float(C[0, 0]), "ms_per_segment": float(C[1, 0]),
           "rms_residual_ms": float(np.sqrt(np.mean((X @ C[:, 0] - Y[:, 0]) ** 2))), "rows": len(Y),
           "stages": {k: {"ms_per_640x480_pixels": float(C[0, j + 1]), "ms_per_segment": float(C[1, j + 1])} for j, k in enumerate(stages)}}
    print(f"least squares over {len(Y)} TUM rows: wall ms = {C[0, 0]:.1f} * pixels/(640*480) + {C[1, 0]:.2f} * segments "
          f"(rms residual {fit['rms_residual_ms']:.1f} ms)", flush=True)
    if A.stages:
        print("    per stage (ms per 640x480 pixels, ms per segment): "
              + ", ".join(f"{k} {v['ms_per_640x480_pixels']:.1f} / {v['ms_per_segment']:.2f}" for k, v in fit["stages"].items()), flush=True)
batch = {}
if A.workers:
    tum = [fr for name, fr in frames if name.startswith("tum") and "/" not in name]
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
out.write_text(json.dumps({"repo": A.repo, "reps": A.reps, "subsample": SUBS, "overrides": KW, "rows": rows, "fit": fit, "batch": batch}, indent=1))
print("wrote", out)
