"""Where the time of ``segment()`` goes on Kinect frames: a cProfile of TUM fr1_rpy frames
0/15/30/45/200 (640x480), the self time per frame grouped into compiled numba kernels, torch
built-ins, NumPy, OpenCV, the project's Python (its own lines, including the tensor operators they
issue, which cProfile does not list as calls) and other Python; then the project functions with
the most self time. cProfile adds a few microseconds per call, so the Python shares are somewhat
inflated; use ``scripts/time_segmentation_tum.py`` for wall times.

    ENV3D_DATA=../shared/data .venv/bin/python scripts/profile_segmentation_tum.py [--reps 2] [--top 25] [--out PATH]
        [--callees leftovers,_reclaim,describe_frame] [--set mode=planes]

``--callees NAMES``: for each named project function, its cumulative time per frame split into its
direct callees (the time of their calls from it, cumulative) and its own lines (the rest: its
Python and the tensor operators it issues inline).
"""
from __future__ import annotations

import argparse
import cProfile
import json
import pathlib
import pstats
import sys

import numpy as np

from _overrides import add_set_argument, parse_sets  # (scripts/, on the path as the running script's folder)

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_CV2 = ("findContours", "connectedComponents", "approxPolyDP", "morphologyEx", "copyMakeBorder", "contourArea",
        "boundingRect", "cvtColor", "calcHist")


def group(fn: str, name: str) -> str:
    """The category of a cProfile entry (file, function name)."""
    if fn == "~":
        if "torch" in name:
            return "torch built-ins"
        if "numpy" in name or "ndarray" in name:
            return "NumPy built-ins"
        if any(c in name for c in _CV2) or "cv2" in name:
            return "OpenCV"
        return "other built-ins"
    if "env3d_torch" in fn:
        return "compiled kernels" if "kernel" in name else "project Python"
    if "/torch/" in fn:
        return "torch Python"
    if "/numpy/" in fn:
        return "NumPy Python"
    return "other Python"


def callee_split(stats: dict, name: str, n: int, top: int = 25) -> dict:
    """The cumulative time per frame (ms) of the project function ``name`` (all its definitions;
    cProfile counts a recursive call's time once) and the cumulative time of each direct callee's
    calls from it (its recursive calls are not a callee); prints the table. ``stats``:
    ``pstats.Stats(...).stats``; ``n`` frames."""
    keys = [k for k in stats if "env3d_torch" in k[0] and k[2] == name]
    if not keys:
        print(f"\n{name}: not found in the profile")
        return {}
    cum = sum(stats[k][3] for k in keys)
    parts: dict = {}
    for g, (_, _, _, _, callers) in stats.items():
        if g in keys:
            continue
        for k in keys:
            if k in callers:
                label = (g[0].split("env3d_torch/")[-1] + ":" + g[2]) if g[0] != "~" else g[2]
                parts[label] = parts.get(label, 0.0) + callers[k][3]
    own = cum - sum(parts.values())
    print(f"\n{name}: {cum * 1e3 / n:.1f} ms per frame (cumulative); its own lines {own * 1e3 / n:.1f} ms; direct callees:")
    rows = sorted(parts.items(), key=lambda kv: -kv[1])
    for label, t in rows[:top]:
        print(f"  {t * 1e3 / n:7.2f}  {label}")
    return {"cum_ms": cum * 1e3 / n, "own_ms": own * 1e3 / n, "callees_ms": {k: v * 1e3 / n for k, v in rows}}


def tum_frames(ids=(0, 15, 30, 45, 200)) -> list:
    """TUM fr1_rpy depth frames ``ids`` as :class:`env3d_torch.Frames` (fr1 intrinsics), ``[]``
    when the data is absent."""
    import env3d_torch
    from env3d_torch import Frames
    from PIL import Image

    deps = sorted((env3d_torch.data_root() / "tum_fr1_rpy" / "depth").glob("*.png"))
    if not deps:
        return []
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
    return [Frames.from_depth((np.asarray(Image.open(deps[i]), np.float32) / 5000.0)[None], K[None]) for i in ids]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--out", default=None)
    ap.add_argument("--callees", default="", help="comma-separated project function names: their time split into direct callees")
    add_set_argument(ap)
    A = ap.parse_args()
    kw = parse_sets(A.set)
    import env3d_torch

    frames = tum_frames()
    if not frames:
        print(f"no TUM frames under {env3d_torch.data_root() / 'tum_fr1_rpy'}")
        return
    for f in frames:  # compile / warm up
        env3d_torch.segment(f, **kw)
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(A.reps):
        for f in frames:
            env3d_torch.segment(f, **kw)
    pr.disable()
    n = A.reps * len(frames)
    stats = pstats.Stats(pr).stats
    groups: dict = {}
    funcs = []
    for (fn, _, name), (_, nc, tt, ct, _) in stats.items():
        g = groups.setdefault(group(fn, name), [0, 0.0])
        g[0] += nc
        g[1] += tt
        if "env3d_torch" in fn:
            funcs.append((tt, ct, nc, fn.split("env3d_torch/")[-1] + ":" + name))
    total = sum(v[1] for v in groups.values())
    print(f"self time per frame, {n} frames (cProfile): total {total * 1e3 / n:.1f} ms")
    print(f"{'group':18s} {'calls/frame':>11s} {'ms/frame':>9s} {'share':>6s}")
    rows = {}
    for g, (c, t) in sorted(groups.items(), key=lambda kv: -kv[1][1]):
        rows[g] = {"calls_per_frame": c / n, "ms_per_frame": t * 1e3 / n, "share": t / total}
        print(f"{g:18s} {c / n:11.0f} {t * 1e3 / n:9.1f} {t / total:6.1%}")
    print(f"\nproject functions by self time (ms/frame self, cumulative, calls/frame):")
    top = []
    for tt, ct, nc, name in sorted(funcs, reverse=True)[:A.top]:
        top.append({"function": name, "self_ms": tt * 1e3 / n, "cum_ms": ct * 1e3 / n, "calls": nc / n})
        print(f"  {tt * 1e3 / n:7.2f} {ct * 1e3 / n:8.2f} {nc / n:7.0f}  {name}")
    split = {}
    for want in [w for w in A.callees.split(",") if w]:
        split[want] = callee_split(stats, want, n, A.top)
    if A.out:
        pathlib.Path(A.out).write_text(json.dumps({"frames": [0, 15, 30, 45, 200], "reps": A.reps, "groups": rows, "top": top,
                                                   "callees": split, "overrides": kw}, indent=1))
        print("wrote", A.out)


if __name__ == "__main__":
    main()
