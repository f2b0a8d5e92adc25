"""Speed of GRG segmentation (env3d_torch.segment) beside Open3D / kornia peers on one 640x480
frame. Median of repeated runs; prints tables and writes benchmarks/results/segmentation.json.

Frames: the synthetic kitchen preset (structured-light noise) and the scene of the
``segmentation_scene`` check (``../shared/checks/common.py``: floor, wall, box, two cylinders),
when the checks are there. Besides wall time (what the check measures) the CPU time of the calling
thread (``time.process_time``) is reported: on the shared machine it is the steadier figure.

Tables:
* methods: GRG full / planes only (with and without the re-split) / no hulls / B=8 per frame
  (also B=1, B=8 and B=8 with ``workers=2`` in alternating rounds, B=1 and B=8 in turn first; the worker processes' CPU time
  is not the calling thread's, so that row has wall time only),
  Open3D and kornia peers;
* stages: median per-stage wall times of ``segment()`` (``meta["times_ms"]`` of the GRG stages,
  ``meta["time_ms"]["describe"]``), and the description parts (contours, with and without their 1/4 px edge
  offset, colour);
* normals: the per-pixel normals the segmenter could use (``env3d_torch.normals`` NNB, the
  private ``grg.fast_normals``) against the block statistics it does use (``cells.cell_stats``).

    .venv/bin/python benchmarks/bench_segmentation.py [--reps 5]
"""
from __future__ import annotations

import argparse
import time
import json
import pathlib
import sys

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _timing import median_time as _median_s, wall_cpu  # noqa: E402


def median_time(f, reps, warm=1):
    """Median wall time in ms."""
    return _median_s(f, reps, warm) * 1e3


def median_cpu(f, reps, warm=1):
    """Median CPU time of this process in ms (``time.process_time``)."""
    return wall_cpu(f, reps, warm)[1] * 1e3


def _scene_frame():
    """The segmentation_scene check's frame (seed 1, its default cylinders), or None."""
    here = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "checks"
    if not (here / "common.py").exists():
        return None
    sys.path.insert(0, str(here))
    from common import cylinder_scene  # noqa: E402
    import env3d_torch

    z, K, _, _ = cylinder_scene(np.random.default_rng(1), cyls=[(-0.25, 1.3, 0.05, 0.5), (0.35, 1.7, 0.035, 0.5)])
    return env3d_torch.Frames.from_depth(torch.as_tensor(z)[None], torch.as_tensor(K)[None])


def stage_table(fr, reps):
    """Median per-stage wall times (ms) of ``segment(fr)`` over ``reps`` calls."""
    import env3d_torch

    acc: dict = {}
    for _ in range(reps + 1):
        r = env3d_torch.segment(fr)[0]
        for k, v in r.meta["times_ms"].items():
            acc.setdefault(k, []).append(v)
        acc.setdefault("describe", []).append(r.meta["time_ms"]["describe"])
    return {k: float(np.median(v[1:])) for k, v in acc.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "segmentation.json"))
    A = ap.parse_args()
    import env3d_torch
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise
    from env3d_torch.segmentation import grg as G
    from env3d_torch.segmentation.cells import cell_stats
    from env3d_torch.segmentation.describe import describe_frame

    scene = make_preset("kitchen", "near", seed=0)
    r = render(scene, H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
    fr = r.frames(depth=depth)
    frc = env3d_torch.Frames.from_depth(depth, r.K, color=r.color)
    fr8 = env3d_torch.Frames.cat([fr] * 8)
    seg = env3d_torch.segment
    rows, cpu = {}, {}
    for name, f, n in (("GRG full (B=1)", lambda: seg(fr), A.reps), ("GRG planes only (B=1)", lambda: seg(fr, mode="planes"), A.reps),
                       ("GRG planes only, no re-split (B=1)", lambda: seg(fr, mode="planes", resplit=False), A.reps),
                       ("GRG full, no hulls (B=1)", lambda: seg(fr, hulls=False), A.reps),
                       ("GRG full + colour (B=1)", lambda: seg(frc), A.reps)):
        rows[name] = median_time(f, n)
        cpu[name] = median_cpu(f, n)
    rows["GRG full per frame (B=8)"] = median_time(lambda: seg(fr8), max(1, A.reps // 2)) / 8
    cpu["GRG full per frame (B=8)"] = median_cpu(lambda: seg(fr8), max(1, A.reps // 2)) / 8
    # B=1 and B=8 in alternating rounds (8 single frames and one batch of 8, every other round the
    # batch first): the same minutes, so the machine's drift does not enter the comparison
    w1, w8, c1, c8, ww = [], [], [], [], []
    seg(fr8, workers=2)  # forks the worker pool once

    def singles():
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(8):
            seg(fr)
        w1.append((time.perf_counter() - t0) / 8)
        c1.append((time.process_time() - c0) / 8)

    def batch():
        c0, t0 = time.process_time(), time.perf_counter()
        seg(fr8)
        w8.append((time.perf_counter() - t0) / 8)
        c8.append((time.process_time() - c0) / 8)

    for rnd in range(A.reps):
        for f in ((singles, batch) if rnd % 2 == 0 else (batch, singles)):
            f()
        t0 = time.perf_counter()
        seg(fr8, workers=2)
        ww.append((time.perf_counter() - t0) / 8)
    rows["GRG full (B=1), alternating with B=8"], cpu["GRG full (B=1), alternating with B=8"] = float(np.median(w1)) * 1e3, float(np.median(c1)) * 1e3
    rows["GRG full per frame (B=8), alternating"], cpu["GRG full per frame (B=8), alternating"] = float(np.median(w8)) * 1e3, float(np.median(c8)) * 1e3
    rows["GRG full per frame (B=8, workers=2), alternating"] = float(np.median(ww)) * 1e3
    frs = _scene_frame()
    if frs is not None:
        rows["GRG full, check scene (B=1)"] = median_time(lambda: seg(frs), A.reps)
        cpu["GRG full, check scene (B=1)"] = median_cpu(lambda: seg(frs), A.reps)
        rows["GRG planes only, check scene (B=1)"] = median_time(lambda: seg(frs, mode="planes"), A.reps)
        cpu["GRG planes only, check scene (B=1)"] = median_cpu(lambda: seg(frs, mode="planes"), A.reps)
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
    print(f"{'method':40s} {'wall ms':>9s} {'cpu ms':>8s}")
    for k, v in rows.items():
        c = f"{cpu[k]:8.1f}" if k in cpu else f"{'':8s}"
        print(f"{k:40s} {v:9.1f} {c}")

    # stages (the check scene when available: that frame is what run.sh segmentation_scene times)
    fst = frs if frs is not None else fr
    stages = stage_table(fst, A.reps)
    print(f"\nstages of segment() on the {'check scene' if frs is not None else 'kitchen'} frame (median wall ms)")
    for k, v in stages.items():
        print(f"  {k:14s} {v:7.2f}")
    print(f"  {'sum':14s} {sum(stages.values()):7.2f}")

    # description parts on the kitchen frame (with colour)
    from env3d_torch._threads import torch_threads

    with torch_threads(1):
        Pk = env3d_torch.unproject(frc) * frc.valid
        fs = G.grg_frames(Pk, frc.valid, frc.K, G.GRGParams())[0]
        Kk = frc.K[0]
        desc = {"describe, no hulls": median_cpu(lambda: describe_frame(fs, Pk[0], Kk, hulls=False), A.reps * 4),
                "describe, hulls": median_cpu(lambda: describe_frame(fs, Pk[0], Kk), A.reps * 4),
                "describe, hulls, no edge offset": median_cpu(lambda: describe_frame(fs, Pk[0], Kk, edge_px=0.0), A.reps * 4),
                "describe, hulls + colour": median_cpu(lambda: describe_frame(fs, Pk[0], Kk, color=frc.color[0]), A.reps * 4)}
        print(f"\ndescription of the kitchen frame ({int(fs.type.shape[0])} segments), median cpu ms")
        for k, v in desc.items():
            print(f"  {k:32s} {v:7.2f}")
        # normals the segmenter could use vs. the block statistics it uses
        Pd, Vd = Pk.detach(), frc.valid
        from env3d_torch.normals import normals as proj_normals

        nrm = {"cells.cell_stats (10 px blocks, used)": median_cpu(lambda: cell_stats(Pd, Vd, 10), A.reps),
               "grg.fast_normals (box r=5)": median_cpu(lambda: G.fast_normals(Pd, Vd, 5), A.reps),
               "env3d_torch.normals nnb": median_cpu(lambda: proj_normals(Pd, method="nnb", num_threads=1), A.reps)}
    print("\nnormals / block statistics at 640x480, 1 thread, median cpu ms")
    for k, v in nrm.items():
        print(f"  {k:38s} {v:7.1f}")

    res = seg(fr)[0]
    info = {"times_ms": rows, "cpu_ms": cpu, "stage_ms": stages, "describe_cpu_ms": desc, "normals_cpu_ms": nrm,
            "n_segments": len(res.segments), "torch_threads": torch.get_num_threads(),
            "note": "shared 2-core CPU, timings noisy (2-4x pessimistic)"}
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
