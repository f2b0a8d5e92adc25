"""Normal accuracy evaluation (SPEC 4.2, Table 6.1 protocol) of NNB, integral, PCA, kornia and Open3D.

1. Synthetic walls at 1.5 m, facing the camera (0 deg) and turned by 30 deg, 640x480, K = 525/525/319.5/239.5,
   structured-light noise (sigma = 1.425e-3 z^2, then 1/5000 m quantisation;
   ``env3d_torch.data.synthetic.structured_light_noise``). Ground truth: the exact wall normal, and (as in
   the source) a least-squares plane fit of the noisy points. Metrics: mean angular error, share of normals
   within 14 deg ("good"), share of pixels with a normal.
2. Real TUM fr1_rpy frames (``--frames``): agreement with Open3D's PCA normals (KNN 30, oriented towards
   the camera), and the error against a RANSAC plane (Open3D ``segment_plane``, 1 cm) fitted to the frame's
   largest planar region, on that region's inliers.

Prints tables and writes ``benchmarks/results/eval_normals.json``.

    .venv/bin/python scripts/eval_normals.py [--frames 0 100 200 300 400] [--H 480 --W 640]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch import Frames, data_root, unproject  # noqa: E402
from env3d_torch.normals import normals  # noqa: E402

METHODS = ["nnb", "integral", "pca", "kornia", "open3d"]


def estimate(method: str, fr: Frames) -> tuple[np.ndarray, np.ndarray]:
    """(H,W,3) unit normals towards the camera and (H,W) bool 'has a normal'."""
    P = unproject(fr)[0].numpy().transpose(1, 2, 0)
    valid = fr.valid[0, 0].numpy()
    if method in ("nnb", "integral", "pca"):
        N, V = normals(fr, method=method)
        return N[0].numpy().transpose(1, 2, 0), V[0, 0].numpy()
    if method == "kornia":
        import kornia

        N = kornia.geometry.depth.depth_to_normals(fr.depth, fr.K)[0].numpy().transpose(1, 2, 0)
        N = np.where(((N * P).sum(-1) > 0)[..., None], -N, N)  # kornia points away from the camera
        ok = valid & np.isfinite(N).all(-1) & (np.abs(N).sum(-1) > 0)
        # kornia has no validity: a normal next to a hole mixes in the zero points; count all valid pixels
        return np.nan_to_num(N), ok
    if method == "open3d":
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[valid].astype(np.float64)))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
        pc.orient_normals_towards_camera_location()
        N = np.zeros(P.shape)
        N[valid] = np.asarray(pc.normals)
        return N, valid.copy()
    raise ValueError(method)


def ang(N: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((N * ref).sum(-1), -1, 1)))


def plane_fit_normal(X: np.ndarray) -> np.ndarray:
    c = X.mean(0)
    _, _, Vt = np.linalg.svd(X - c, full_matrices=False)
    n = Vt[-1]
    return -n if n @ c > 0 else n


def walls(H: int, W: int, seed: int) -> list[dict]:
    from env3d_torch.data.synthetic import structured_light_noise

    K = np.array([[525.0 * W / 640, 0, (W - 1) / 2], [0, 525.0 * H / 480, (H - 1) / 2], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    out = []
    for tilt in (0, 30):
        a = math.radians(tilt)
        n_gt = np.array([math.sin(a), 0.0, -math.cos(a)])
        z = 1.5 / -(rays @ n_gt)  # the plane n . x + 1.5 = 0
        zt = torch.tensor(z, dtype=torch.float32)[None, None]
        zn = structured_light_noise(zt, torch.Generator().manual_seed(seed + tilt))
        fr = Frames.from_depth(zn, torch.tensor(K, dtype=torch.float32)[None])
        X = unproject(fr)[0].numpy().transpose(1, 2, 0)[fr.valid[0, 0].numpy()]
        n_fit = plane_fit_normal(X.astype(np.float64))
        rows = {}
        for m in METHODS:
            N, V = estimate(m, fr)
            e = ang(N[V], n_gt)
            ef = ang(N[V], n_fit)
            rows[m] = {"mean_err_deg": float(e.mean()), "mean_err_rad": float(np.radians(e.mean())),
                       "good_14deg": float((e < 14).mean()), "covered": float(V.mean()),
                       "mean_err_vs_fit_deg": float(ef.mean()), "good_vs_fit": float((ef < 14).mean())}
        out.append({"tilt_deg": tilt, "plane_fit_vs_truth_deg": float(ang(n_fit[None], n_gt)[0]), "methods": rows})
    return out


def real_frames(indices: list[int]) -> list[dict]:
    import open3d as o3d
    from PIL import Image

    root = data_root() / "tum_fr1_rpy"
    if not (root / "depth.txt").exists():
        print(f"TUM data absent under {root}: skipping the real-frame part")
        return []
    rows = [l.split() for l in (root / "depth.txt").read_text().splitlines() if l.strip() and not l.startswith("#")]
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
    out = []
    for i in indices:
        z = np.array(Image.open(root / rows[i][1])).astype(np.float32) / 5000.0
        fr = Frames.from_depth(z[None], K[None])
        est = {m: estimate(m, fr) for m in METHODS}
        No, Vo = est["open3d"]
        # largest planar region: RANSAC plane on the valid points
        P = unproject(fr)[0].numpy().transpose(1, 2, 0)
        valid = fr.valid[0, 0].numpy()
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[valid].astype(np.float64)))
        o3d.utility.random.seed(0)
        plane, inl = pc.segment_plane(0.01, 3, 500)
        n_pl = np.asarray(plane[:3], np.float64)
        n_pl /= np.linalg.norm(n_pl)
        inl_mask = np.zeros(valid.sum(), bool)
        inl_mask[np.asarray(inl)] = True
        region = np.zeros_like(valid)
        region[valid] = inl_mask
        X = P[region].astype(np.float64)
        n_pl = plane_fit_normal(X)  # least-squares refit on the inliers
        res = {"frame": i, "plane_pixels": int(region.sum())}
        for m in METHODS:
            N, V = est[m]
            both = V & Vo
            ag = ang(N[both], No[both])
            pr = V & region
            ep = ang(N[pr], n_pl)
            res[m] = {"median_vs_open3d_deg": float(np.median(ag)) if ag.size else float("nan"),
                      "good_vs_open3d": float((ag < 14).mean()) if ag.size else float("nan"),
                      "covered": float(V.sum() / max(valid.sum(), 1)),
                      "plane_mean_err_deg": float(ep.mean()) if ep.size else float("nan"),
                      "plane_good_14deg": float((ep < 14).mean()) if ep.size else float("nan"),
                      "plane_covered": float(pr.sum() / max(region.sum(), 1))}
        out.append(res)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="*", default=[0, 100, 200, 300, 400])
    ap.add_argument("--H", type=int, default=480)
    ap.add_argument("--W", type=int, default=640)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "eval_normals.json"))
    A = ap.parse_args()
    res = {"walls": walls(A.H, A.W, A.seed), "tum": real_frames(A.frames)}
    print(f"Synthetic walls at 1.5 m, {A.H}x{A.W}, structured-light noise (Table 6.1 protocol)")
    print(f"{'tilt':>4s} {'method':9s} {'err deg':>8s} {'err rad':>8s} {'good<14':>8s} {'covered':>8s} {'err vs fit':>10s}")
    for w in res["walls"]:
        for m, r in w["methods"].items():
            print(f"{w['tilt_deg']:4d} {m:9s} {r['mean_err_deg']:8.2f} {r['mean_err_rad']:8.4f} {r['good_14deg']:8.1%} "
                  f"{r['covered']:8.1%} {r['mean_err_vs_fit_deg']:10.2f}")
    if res["tum"]:
        print("\nReal TUM fr1_rpy frames: agreement with Open3D PCA normals (KNN 30) and error on the RANSAC plane")
        print(f"{'frame':>5s} {'method':9s} {'med vs o3d':>10s} {'<14 vs o3d':>10s} {'covered':>8s} {'plane err':>9s} {'plane <14':>9s}")
        for f in res["tum"]:
            for m in METHODS:
                r = f[m]
                print(f"{f['frame']:5d} {m:9s} {r['median_vs_open3d_deg']:10.2f} {r['good_vs_open3d']:10.1%} {r['covered']:8.1%} "
                      f"{r['plane_mean_err_deg']:9.2f} {r['plane_good_14deg']:9.1%}")
        summ = {m: {k: float(np.nanmean([f[m][k] for f in res["tum"]])) for k in res["tum"][0][m]} for m in METHODS}
        res["tum_mean"] = summ
        print("mean over frames:")
        for m in METHODS:
            s = summ[m]
            print(f"      {m:9s} {s['median_vs_open3d_deg']:10.2f} {s['good_vs_open3d']:10.1%} {s['covered']:8.1%} "
                  f"{s['plane_mean_err_deg']:9.2f} {s['plane_good_14deg']:9.1%}")
    out = pathlib.Path(A.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
