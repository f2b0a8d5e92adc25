"""Speed of GRG segmentation (env3d_torch.segment) beside Open3D / kornia peers on one 640x480
frame (synthetic kitchen preset with structured-light noise). Median of repeated runs; prints a table
and writes benchmarks/results/segmentation.json.

    .venv/bin/python benchmarks/bench_segmentation.py [--reps 5]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _timing import median_time as _median_s  # noqa: E402


def median_time(f, reps, warm=1):
    """Median wall time in ms."""
    return _median_s(f, reps, warm) * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "segmentation.json"))
    A = ap.parse_args()
    import env3d_torch
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    scene = make_preset("kitchen", "near", seed=0)
    r = render(scene, H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
    fr = r.frames(depth=depth)
    fr8 = env3d_torch.Frames.cat([fr] * 8)
    seg = env3d_torch.segment
    rows = {}
    rows["GRG full (B=1)"] = median_time(lambda: seg(fr), A.reps)
    rows["GRG planes only (B=1)"] = median_time(lambda: seg(fr, mode="planes"), A.reps)
    rows["GRG full, no hulls (B=1)"] = median_time(lambda: seg(fr, hulls=False), A.reps)
    rows["GRG full per frame (B=8)"] = median_time(lambda: seg(fr8), max(1, A.reps // 2)) / 8
    P = (env3d_torch.unproject(fr) * fr.valid)[0].reshape(3, -1).T
    pts = P[fr.valid.reshape(-1)].double().numpy()
    try:
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        rows["Open3D estimate_normals KNN30"] = median_time(lambda: pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30)), 3)
        rows["Open3D segment_plane (1 plane)"] = median_time(lambda: pc.segment_plane(0.02, 3, 200), 3)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
        rows["Open3D detect_planar_patches"] = median_time(lambda: pc.detect_planar_patches(), 1)
    except Exception as e:  # pragma: no cover
        print("open3d skipped:", e)
    try:
        import kornia

        d = fr.depth
        rows["kornia depth_to_normals"] = median_time(lambda: kornia.geometry.depth.depth_to_normals(d, fr.K), A.reps)
    except Exception as e:  # pragma: no cover
        print("kornia skipped:", e)
    res = seg(fr)[0]
    info = {"times_ms": rows, "n_segments": len(res.segments), "stage_ms": res.meta["times_ms"],
            "torch_threads": torch.get_num_threads(), "note": "shared 2-core CPU, timings noisy (2-4x pessimistic)"}
    print(f"{'method':40s} {'ms':>9s}")
    for k, v in rows.items():
        print(f"{k:40s} {v:9.1f}")
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
