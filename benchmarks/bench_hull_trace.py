"""The cost of the 1/4 px hull trace (default ``edge_px = 0.25``) of the description's masks.

Per mask (``contours.mask_polygons``), by the size of the mask's box: the trace at twice the
resolution (``cv2.resize`` + ``findContours``) against the 2x trace's contours derived from the
mask's own trace (``rings._fine_chains_kernel``); per frame, also all masks in one mosaic
(``contours.label_polygons``, what ``describe_frame`` calls). The masks are those ``segment()``
traces on TUM fr1_rpy frames 0/15/30/45/200, the kitchen preset (near, seed 0) and the
segmentation_scene check's frame (seed 1, when ``../shared/checks`` is present). All paths must
give the same polygons; the script counts the masks where they differ (0 expected). One thread,
median of ``--reps`` calls, the paths alternated. Writes JSON.

    ENV3D_DATA=../shared/data .venv/bin/python benchmarks/bench_hull_trace.py [--reps 7] [--out PATH]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import env3d_torch as m  # noqa: E402
from env3d_torch.segmentation import contours, describe, rings  # noqa: E402

_BINS = (0, 2000, 5000, 8000, 20000, 50000, 10 ** 9)


def _frames() -> dict:
    sets = {}
    root = m.data_root() / "tum_fr1_rpy"
    if root.is_dir():
        seq = m.TumSequence(root)
        sets["tum"] = [seq[i] for i in (0, 15, 30, 45, 200)]
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    r = render(make_preset("kitchen", "near", seed=0), H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
    sets["kitchen"] = [r.frames(depth=depth)]
    here = ROOT / ".." / "shared" / "checks"
    if (here / "common.py").exists():
        sys.path.insert(0, str(here))
        from common import cylinder_scene  # noqa: E402

        z, K, _, _ = cylinder_scene(np.random.default_rng(1), cyls=[(-0.25, 1.3, 0.05, 0.5), (0.35, 1.7, 0.035, 0.5)])
        sets["scene_check"] = [m.Frames.from_depth(torch.as_tensor(z)[None], torch.as_tensor(K)[None])]
    return sets


def _calls(frames) -> list:
    """The arguments ``(key, boxes, ids, eps_px, min_area_px)`` of the description's
    ``label_polygons`` call on each frame."""
    got, orig = [], describe.label_polygons

    def cap(key, boxes, ids, *a):
        got.append((key.copy(), [list(b) for b in boxes], list(ids)) + tuple(a))
        return orig(key, boxes, ids, *a)

    describe.label_polygons = cap
    try:
        for fr in frames:
            m.segment(fr)
    finally:
        describe.label_polygons = orig
    return got


def _masks(call) -> list:
    """The (mask, args, kwargs) of ``mask_polygons`` for each label of one call."""
    key, boxes, ids, eps, amin = call
    return [(key[r0:r0 + h, c0:c0 + w] == (k + 1), (eps,), {"min_area_px": amin}) for k in ids for c0, r0, w, h in [boxes[k]]]


def _same(x, y) -> bool:
    (p1, h1), (p2, h2) = x, y
    if (p1 is None) != (p2 is None) or (p1 is not None and not np.array_equal(p1, p2)):
        return False
    return len(h1) == len(h2) and all(np.array_equal(a, b) for a, b in zip(h1, h2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "hull_trace.json"))
    A = ap.parse_args()
    if not rings.available():
        raise SystemExit("numba is not available: only the 2x trace runs")
    torch.set_num_threads(1)
    thr = contours._FINE_FROM_PX

    def derived(mask, *a, **k):
        contours._FINE_FROM_PX = 0
        try:
            return contours.mask_polygons(mask, *a, **k)
        finally:
            contours._FINE_FROM_PX = thr

    def traced(mask, *a, **k):
        contours._FINE_FROM_PX = 10 ** 12
        try:
            return contours.mask_polygons(mask, *a, **k)
        finally:
            contours._FINE_FROM_PX = thr

    out = {"threshold_px": thr, "sets": {}}
    print(f"{'set':12s} {'box px':>18s} {'masks':>6s} {'2x trace us':>12s} {'derived us':>11s}")
    for name, frames in _frames().items():
        calls = _calls(frames)
        masks = [x for c in calls for x in _masks(c)]
        rows = []
        for mk, a, k in masks:
            derived(mk, *a, **k)
            t_d, t_t = [], []
            for _ in range(A.reps):
                t0 = time.perf_counter()
                derived(mk, *a, **k)
                t1 = time.perf_counter()
                traced(mk, *a, **k)
                t2 = time.perf_counter()
                t_d.append(t1 - t0)
                t_t.append(t2 - t1)
            rows.append((int((mk.shape[0] + 2) * (mk.shape[1] + 2)), float(np.median(t_t)) * 1e6, float(np.median(t_d)) * 1e6))
        differ = sum(not _same(derived(mk, *a, **k), traced(mk, *a, **k)) for mk, a, k in masks)
        t_b, t_s = [], []  # per frame: all labels in one mosaic against the masks one by one (switched)
        for _ in range(A.reps):
            for c in calls:
                t0 = time.perf_counter()
                contours.label_polygons(*c)
                t1 = time.perf_counter()
                for mk, a, k in _masks(c):
                    contours.mask_polygons(mk, *a, **k)
                t2 = time.perf_counter()
                t_b.append(t1 - t0)
                t_s.append(t2 - t1)
        for c in calls:
            got = contours.label_polygons(*c)
            differ += sum(not _same(got[kk], traced(mk, *a, **k)) for kk, (mk, a, k) in zip(c[2], _masks(c)))
        bins = []
        for lo, hi in zip(_BINS[:-1], _BINS[1:]):
            sel = [r for r in rows if lo <= r[0] < hi]
            if sel:
                bins.append(dict(box_px=[lo, hi], masks=len(sel), traced_us=float(np.mean([r[1] for r in sel])),
                                 derived_us=float(np.mean([r[2] for r in sel]))))
                print(f"{name:12s} {f'[{lo}, {hi})':>18s} {len(sel):6d} {bins[-1]['traced_us']:12.1f} {bins[-1]['derived_us']:11.1f}")
        n = len(frames)
        per = dict(traced=sum(r[1] for r in rows) / n / 1e3, derived=sum(r[2] for r in rows) / n / 1e3,
                   switched=sum(r[2] if r[0] >= thr else r[1] for r in rows) / n / 1e3,
                   switched_loop=float(np.median(t_s)) * 1e3, mosaic=float(np.median(t_b)) * 1e3)
        print(f"{name:12s} per frame ms: 2x trace {per['traced']:.2f}, derived {per['derived']:.2f}, "
              f"switched at {thr} px {per['switched']:.2f} (as a loop {per['switched_loop']:.2f}), one mosaic {per['mosaic']:.2f}; "
              f"masks whose polygons differ: {differ}")
        out["sets"][name] = dict(frames=n, masks=len(masks), differ=differ, bins=bins, per_frame_ms=per)
    p = pathlib.Path(A.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=1))
    print("wrote", p)


if __name__ == "__main__":
    main()
