"""Speed of refine_primitives on a 640x480 frame with ~50 segments, side by side with peers.

Scene: a random plane/cylinder scene (env3d_torch.primitives.scenes) whose plane segments are cut
into tiles so the frame holds ~50 segments; structured-light noise 1.5 x Kinect; closed-form
initial descriptions. Timed (median of repeats): refine_primitives, 10 iterations, under
torch.no_grad, with the autograd graph (forward only) and forward + backward of a loss on all
parameters; unrolled and implicit modes. Peers in the same run: Open3D ``segment_plane`` (RANSAC,
per plane segment) and SciPy ``least_squares`` (robust geometric cylinder fit, per cylinder),
with their accuracy on the same segments.

Usage: .venv/bin/python benchmarks/bench_refine.py [--repeats 7] [--threads 1] [--baseline REV]
(``--baseline 3ac1805`` also times the refinement code of that revision in the same run.)
Writes benchmarks/results/refine.json. The CPU is shared: timings can be 2-4x pessimistic.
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
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _timing import package_at  # noqa: E402

from env3d_torch import Frames, unproject  # noqa: E402
from env3d_torch.primitives import refine_primitives  # noqa: E402
from env3d_torch.primitives.scenes import (  # noqa: E402
    closed_form_segmentation, kinect_K, random_scene, render_primitives, structured_light_noise,
)


CPU_MS: dict = {}


def median_ms(f, n, warm=1, key=None):
    """Median wall time (ms); the median process CPU time goes to CPU_MS[key] (on a shared,
    oversubscribed CPU the CPU time is the better measure of the work done)."""
    for _ in range(warm):
        f()
    ts, cs = [], []
    for _ in range(n):
        c = time.process_time()
        t = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t) * 1e3)
        cs.append((time.process_time() - c) * 1e3)
    if key is not None:
        CPU_MS[key] = float(np.median(cs))
    return float(np.median(ts))


def ang(a, b):
    a = np.asarray(a, np.float64).reshape(-1)
    b = np.asarray(b, np.float64).reshape(-1)
    return math.acos(min(1.0, abs(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))))


def tiled_scene(seed: int, H: int, W: int, tile: int, noise: float):
    rng = np.random.default_rng(seed)
    prims = random_scene(rng, H, W, n_cyl=2)
    K = kinect_K(H, W)
    z, lab = render_primitives(K, H, W, prims)
    zn = structured_light_noise(z, noise, torch.Generator().manual_seed(seed))
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    tid = (v // tile) * ((W + tile - 1) // tile) + (u // tile)
    new = torch.full_like(lab, -1)
    gt, cls = [], []
    key = torch.where(lab >= 0, lab * 100000 + torch.where(torch.tensor([p["cls"] == "plane" for p in prims])[lab.clamp_min(0)], tid, 0), -1)
    ids, inv = torch.unique(key, return_inverse=True)
    for j, k in enumerate(ids.tolist()):
        if k < 0:
            continue
        m = inv == j
        if int(m.sum()) < 200:
            continue
        sid = len(gt)
        new[m] = sid
        gt.append(prims[k // 100000])
        cls.append(prims[k // 100000]["cls"])
    return zn, K, new, gt, cls


def load_baseline(rev: str):
    """``env3d_torch/primitives`` as of git revision ``rev`` (see ``_timing.package_at``)."""
    return package_at(rev, "primitives")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--H", type=int, default=480)
    ap.add_argument("--W", type=int, default=640)
    ap.add_argument("--tile", type=int, default=96)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--baseline", default=None, metavar="REV",
                    help="also time env3d_torch/primitives at this git revision in the same run (e.g. 3ac1805)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/refine.json"))
    A = ap.parse_args()
    torch.set_num_threads(A.threads)
    zn, K, lab, gt, cls = tiled_scene(7, A.H, A.W, A.tile, 1.5)
    fr = Frames.from_depth(zn.float()[None], K.float()[None])
    seg = closed_form_segmentation(fr, lab[None], [cls])
    S = len(seg[0].segments)
    n_cyl = sum(c == "cylinder" for c in cls)
    rows = {}
    if A.baseline:
        base = load_baseline(A.baseline)
        for mode in ("unrolled", "implicit"):
            key = f"baseline {A.baseline}: refine {mode}, no_grad"
            with torch.no_grad():
                rows[key] = median_ms(lambda: base.refine_primitives(fr, seg, iterations=A.iterations, mode=mode), A.repeats, key=key)
    for mode in ("unrolled", "implicit"):
        with torch.no_grad():
            rows[f"refine {mode}, no_grad"] = median_ms(lambda: refine_primitives(fr, seg, iterations=A.iterations, mode=mode), A.repeats, key=f"refine {mode}, no_grad")

        def fwd():
            zt = fr.depth.clone().requires_grad_(True)
            return refine_primitives(Frames.from_depth(zt, fr.K), seg, iterations=A.iterations, mode=mode), zt

        rows[f"refine {mode}, graph (forward)"] = median_ms(fwd, A.repeats, key=f"refine {mode}, graph (forward)")

        def fwd_bwd():
            ref, zt = fwd()
            loss = sum(sum(torch.as_tensor(v).sum() for v in s.params.values() if torch.is_tensor(v) and v.requires_grad)
                       for s in ref[0].segments)
            loss.backward()

        rows[f"refine {mode}, forward+backward"] = median_ms(fwd_bwd, max(3, A.repeats // 2), key=f"refine {mode}, forward+backward")
    # accuracy of ours on these segments
    with torch.no_grad():
        ref = refine_primitives(fr, seg, iterations=A.iterations)[0]
    acc = {"ours_plane_err": [], "cf_plane_err": [], "ours_radius_err_mm": [], "cf_radius_err_mm": []}
    for s0, s1 in zip(seg[0].segments, ref.segments):
        p = gt[s0.id]
        if p["cls"] == "plane":
            acc["cf_plane_err"].append(ang(s0.params["normal"], p["normal"]))
            acc["ours_plane_err"].append(ang(s1.params["normal"], p["normal"]))
        else:
            acc["cf_radius_err_mm"].append(abs(float(s0.params["radius"]) - p["radius"]) * 1e3)
            acc["ours_radius_err_mm"].append(abs(float(s1.params["radius"]) - p["radius"]) * 1e3)
    # peers on the same segment points
    P = unproject(fr)[0].permute(1, 2, 0).numpy().astype(np.float64)
    seg_pts = [(s.id, P[(lab == s.id).numpy() & (zn > 0).numpy()]) for s in seg[0].segments]
    try:
        import open3d as o3d

        def o3d_planes():
            out = []
            for sid, X in seg_pts:
                if gt[sid]["cls"] != "plane":
                    continue
                pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X))
                out.append((sid, pc.segment_plane(0.01, 3, 100)[0]))
            return out

        rows["Open3D segment_plane (RANSAC, all plane segments)"] = median_ms(o3d_planes, A.repeats, key="Open3D segment_plane (RANSAC, all plane segments)")
        acc["open3d_plane_err"] = [ang(m[:3], gt[sid]["normal"]) for sid, m in o3d_planes()]
    except Exception as e:  # noqa: BLE001
        print("open3d peer skipped:", e)
    try:
        from scipy.optimize import least_squares

        def scipy_cyl():
            out = []
            for s in seg[0].segments:
                if gt[s.id]["cls"] != "cylinder":
                    continue
                X = dict(seg_pts)[s.id]
                a0 = s.params["axis"].double().numpy()
                o0 = s.params["origin"].double().numpy()
                r0 = float(s.params["radius"])

                def res(q):
                    a = q[:3] / np.linalg.norm(q[:3])
                    p = X - q[3:6]
                    return np.linalg.norm(p - (p @ a)[:, None] * a, axis=1) - q[6]

                sol = least_squares(res, np.r_[a0, o0, r0], loss="huber", f_scale=0.005, max_nfev=50)
                out.append((s.id, sol.x))
            return out

        rows["SciPy least_squares cylinder (huber, all cylinders)"] = median_ms(scipy_cyl, max(3, A.repeats // 2), key="SciPy least_squares cylinder (huber, all cylinders)")
        acc["scipy_radius_err_mm"] = [abs(x[6] - gt[sid]["radius"]) * 1e3 for sid, x in scipy_cyl()]
    except Exception as e:  # noqa: BLE001
        print("scipy peer skipped:", e)
    accm = {k: float(np.mean(v)) for k, v in acc.items() if v}
    print(f"refine_primitives, {A.H}x{A.W}, {S} segments ({S - n_cyl} planes, {n_cyl} cylinders), "
          f"{A.iterations} iterations, {A.threads} thread(s); shared CPU: timings may be 2-4x pessimistic")
    print(f"{'method':58s} {'wall ms':>9s} {'CPU ms':>9s}")
    for k, v in rows.items():
        print(f"{k:58s} {v:9.1f} {CPU_MS.get(k, float('nan')):9.1f}")
    print("accuracy on these segments (mean):", {k: round(v, 5) for k, v in accm.items()})
    out = {"args": vars(A), "segments": S, "cylinders": n_cyl, "time_ms": rows, "cpu_ms": CPU_MS, "accuracy": accm,
           "torch_threads": torch.get_num_threads()}
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
