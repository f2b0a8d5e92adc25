"""Accuracy of the differentiable primitive refinement against closed-form descriptions.

Random ray-cast scenes (floor, wall, optional side wall, a tilted board, 1-2 cylinders with tilted
axes, camera tilted 5-25 deg) with structured-light noise (sigma = k x 1.425e-3 z^2, 1/5000 m
quantisation). Segments are the exact labels (optionally grown by ``--bleed`` px into neighbours
of similar depth, like a segmenter's border errors) or the output of ``env3d_torch.segment``
(``--segmenter env3d``). Closed form = SPEC 4.6 step 6: plane normal from the PCA of the point
normals (6.56), cylinder axis from the normals' scatter and an algebraic circle fit. Also shown for
planes: the point PCA (total least squares) fit, which is already close to optimal.

Usage: .venv/bin/python scripts/eval_refine.py [--scenes 50] [--H 240 --W 320] [--noise 1.5]
Writes benchmarks/results/eval_refine.json.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch import Frames, unproject  # noqa: E402
from env3d_torch.primitives import fit_plane, refine_primitives  # noqa: E402
from env3d_torch.primitives.scenes import (  # noqa: E402
    bleed_labels, closed_form_segmentation, kinect_K, random_scene, render_primitives, structured_light_noise,
)


def ang(a, b) -> float:
    a = torch.as_tensor(a, dtype=torch.float64).detach().reshape(-1)
    b = torch.as_tensor(b, dtype=torch.float64).detach().reshape(-1)
    return math.acos(min(1.0, abs(float(a @ b)) / float(a.norm() * b.norm())))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--H", type=int, default=240)
    ap.add_argument("--W", type=int, default=320)
    ap.add_argument("--noise", type=float, default=1.5, help="noise factor x Kinect sigma")
    ap.add_argument("--bleed", type=int, default=1, help="grow labels by this many px (0 = exact labels)")
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--segmenter", choices=["closed_form", "env3d"], default="closed_form")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/eval_refine.json"))
    A = ap.parse_args()
    torch.set_num_threads(A.threads)
    H, W = A.H, A.W
    K = kinect_K(H, W)
    variants = {
        "huber": dict(loss="huber"),
        "cauchy": dict(loss="cauchy"),
        "huber_implicit": dict(loss="huber", mode="implicit"),
    }
    E = {k: [] for k in ["plane_cf", "plane_pca"] + [f"plane_{v}" for v in variants]}
    for q in ("radius", "axis"):
        E[f"cyl_{q}_cf"] = []
        for v in variants:
            E[f"cyl_{q}_{v}"] = []
    times = {v: [] for v in variants}
    degenerate = {v: 0 for v in variants}
    n_seg = 0
    for sc in range(A.scenes):
        rng = np.random.default_rng(1000 + sc)
        prims = random_scene(rng, H, W)
        z, lab = render_primitives(K, H, W, prims)
        zn = structured_light_noise(z, A.noise, torch.Generator().manual_seed(1000 + sc))
        fr = Frames.from_depth(zn.float()[None], K.float()[None])
        if A.segmenter == "env3d":
            import env3d_torch

            seg = env3d_torch.segment(fr)
            lab_img = torch.as_tensor(seg[0].labels)
            # map each found segment to the GT primitive it overlaps most
            gt_of = {}
            for s in seg[0].segments:
                m = lab_img == int(s.id)
                ids, cnt = torch.unique(lab[m & (lab >= 0)], return_counts=True)
                if len(ids):
                    gt_of[int(s.id)] = int(ids[cnt.argmax()])
        else:
            labels = bleed_labels(lab, A.bleed, depth=zn) if A.bleed else lab
            seg = closed_form_segmentation(fr, labels[None], [[p["cls"] for p in prims]])
            gt_of = {s.id: s.id for s in seg[0].segments}
        pts = unproject(fr)[0].permute(1, 2, 0)
        refs = {}
        for v, kw in variants.items():
            t0 = time.perf_counter()
            with torch.no_grad():
                refs[v] = refine_primitives(fr, seg, iterations=A.iterations, **kw)[0]
            times[v].append((time.perf_counter() - t0) * 1e3)
        for j, s0 in enumerate(seg[0].segments):
            g = gt_of.get(int(s0.id))
            if g is None:
                continue
            p = prims[g]
            c0 = str(s0.cls)
            if c0 != p["cls"]:
                continue
            n_seg += 1
            if p["cls"] == "plane":
                E["plane_cf"].append(ang(s0.params["normal"], p["normal"]))
                m = (torch.as_tensor(seg[0].labels) == int(s0.id)) & (zn > 0)
                n_pca, _, _ = fit_plane(pts[m][None].double())
                E["plane_pca"].append(ang(n_pca[0], p["normal"]))
                for v in variants:
                    s1 = refs[v].segments[j]
                    E[f"plane_{v}"].append(ang(s1.params["normal"], p["normal"]))
                    degenerate[v] += int(s1.extra.get("degenerate", False))
            else:
                E["cyl_radius_cf"].append(abs(float(s0.params["radius"]) - p["radius"]))
                E["cyl_axis_cf"].append(ang(s0.params["axis"], p["axis"]))
                for v in variants:
                    s1 = refs[v].segments[j]
                    E[f"cyl_radius_{v}"].append(abs(float(s1.params["radius"]) - p["radius"]))
                    E[f"cyl_axis_{v}"].append(ang(s1.params["axis"], p["axis"]))
                    degenerate[v] += int(s1.extra.get("degenerate", False))
    summ = {k: {"mean": float(np.mean(v)), "median": float(np.median(v)), "n": len(v)} for k, v in E.items() if v}
    red = {}
    for v in variants:
        for q, base in (("plane", "plane_cf"), ("cyl_radius", "cyl_radius_cf"), ("cyl_axis", "cyl_axis_cf")):
            k = f"{q}_{v}"
            if k in summ and base in summ:
                red[k] = 1 - summ[k]["mean"] / max(summ[base]["mean"], 1e-12)
        if "plane_pca" in summ and f"plane_{v}" in summ:
            red[f"plane_{v}_vs_pointPCA"] = 1 - summ[f"plane_{v}"]["mean"] / max(summ["plane_pca"]["mean"], 1e-12)
    print(f"{A.scenes} scenes {H}x{W}, noise {A.noise} x Kinect, labels: {A.segmenter}"
          f"{' bleed ' + str(A.bleed) + ' px' if A.segmenter == 'closed_form' else ''}, {A.iterations} iterations, {n_seg} segments")
    print(f"{'quantity':34s} {'mean':>10s} {'median':>10s} {'n':>5s}")
    for k, v in summ.items():
        unit = 1e3 if "radius" in k else 1.0
        print(f"{k + (' [mm]' if 'radius' in k else ' [rad]'):34s} {v['mean'] * unit:10.4f} {v['median'] * unit:10.4f} {v['n']:5d}")
    print("reduction of the mean error vs closed form:")
    for k, v in red.items():
        print(f"  {k:32s} {v:7.1%}")
    tm = {v: float(np.median(t)) for v, t in times.items()}
    print("median refine time per frame [ms] (no_grad, %d thread(s), shared CPU):" % A.threads, {k: round(x, 1) for k, x in tm.items()})
    out = {"args": vars(A), "errors": summ, "reduction": red, "time_ms_median": tm, "degenerate": degenerate, "segments": n_seg}
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
