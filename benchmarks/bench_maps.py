"""Benchmark of the hybrid map: GK insertion time per segment at 10/100/500 entries (candidate
test and polygon clipping apart, cf. dissertation Fig. 6.43), PK integration and carving per
640x480 frame, side by side with Open3D's voxel downsampling of the same frame.

    .venv/bin/python benchmarks/bench_maps.py [--repeats 15] [--sizes 10 100 500]

Prints a table and writes ``benchmarks/results/maps.json``. Medians of repeated runs (plus process
CPU time and the best run, which the shared machine's other load disturbs least).
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import statistics
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch import Frames, Segment, SurfaceClass  # noqa: E402
from env3d_torch.maps import GeometricMap, PointMap  # noqa: E402

F64 = torch.float64


def _median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _square(center, n, u, v, half, npts=24):
    """A square hull of ``npts`` vertices (segment-like vertex count)."""
    t = torch.linspace(0, 4, npts + 1, dtype=F64)[:-1]
    s = []
    for x in t:
        k, f = int(x), float(x - int(x))
        a = [(-1 + 2 * f, -1), (1, -1 + 2 * f), (1 - 2 * f, 1), (-1, 1 - 2 * f)][k]
        s.append(center + half * (a[0] * u + a[1] * v))
    return torch.stack(s)


def _plane_segment(center, n, half=0.2):
    n = n / n.norm()
    e = torch.tensor([1.0, 0, 0], dtype=F64) if abs(float(n[0])) < 0.9 else torch.tensor([0, 1.0, 0], dtype=F64)
    u = torch.linalg.cross(n, e)
    u = u / u.norm()
    v = torch.linalg.cross(n, u)
    return Segment(id=0, cls=SurfaceClass.PLANE, n_pixels=1000, centroid=center, params={"normal": n, "d": -(n @ center)},
                   hull=_square(center, n, u, v, half), color=torch.tensor([0.5, 0.5, 0.5]))


def build_map(n_entries: int, seed: int = 0) -> tuple[GeometricMap, list]:
    """A map of ``n_entries`` separate plane patches (random normals and places in a 10 m room)."""
    g = torch.Generator().manual_seed(seed)
    gm = GeometricMap()
    segs = []
    for _ in range(n_entries):
        c = (torch.rand(3, generator=g, dtype=F64) - 0.5) * 10
        n = torch.randn(3, generator=g, dtype=F64)
        segs.append((c, n / n.norm()))
    gm.insert([_plane_segment(c, n) for c, n in segs], torch.eye(4, dtype=F64))
    return gm, segs


def gk_insert_times(sizes=(10, 100, 500), repeats: int = 15) -> list[dict]:
    """Per-segment insertion time (ms) of a merging and of a new segment at each map size."""
    rows = []
    I4 = torch.eye(4, dtype=F64)
    for N in sizes:
        gm, segs = build_map(N)
        c, n = segs[N // 2]
        merge_seg = _plane_segment(c + 0.1 * torch.linalg.cross(n, torch.tensor([0.3, 0.4, 0.5], dtype=F64)), n)
        far = _plane_segment(torch.tensor([50.0, 50.0, 50.0], dtype=F64), torch.tensor([0, 0, 1.0], dtype=F64))

        def ins(seg):
            gm.timings.update(candidates=0.0, clip=0.0, n=0, total=0.0)
            t0 = time.perf_counter()
            c0 = time.process_time()
            ids = gm.insert([seg], I4)
            c = time.process_time() - c0
            t = time.perf_counter() - t0
            return t, gm.timings["candidates"], gm.timings["clip"], c, ids[0]

        res = {"merge": [], "new": []}
        for _ in range(repeats):
            res["merge"].append(ins(merge_seg)[:4])
            t = ins(far)
            res["new"].append(t[:4])
            gm.delete(t[4])  # keep the map size
        row = {"entries": len(gm)}
        for k, v in res.items():
            arr = np.array(v) * 1e3
            row[f"{k}_ms"] = float(np.median(arr[:, 0]))
            row[f"{k}_candidates_ms"] = float(np.median(arr[:, 1]))
            row[f"{k}_clip_ms"] = float(np.median(arr[:, 2]))
            row[f"{k}_cpu_ms"] = float(np.median(arr[:, 3]))
            row[f"{k}_min_ms"] = float(arr[:, 0].min())  # best of the repeats: least disturbed by other load
        rows.append(row)
    return rows


def _frame(H=480, W=640, seed=0):
    """A 640x480 depth frame (wall at 2.5 m, a box at 1.2 m, Kinect-like noise)."""
    g = torch.Generator().manual_seed(seed)
    d = torch.full((1, 1, H, W), 2.5)
    d[..., 150:330, 200:420] = 1.2
    d = d + 0.003 * d * d * torch.randn(d.shape, generator=g)
    K = torch.tensor([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    return Frames.from_depth(d, K, color=torch.rand(1, 3, H, W, generator=g)), K


def pk_times(repeats: int = 7) -> dict:
    import open3d as o3d

    fr, K = _frame()
    T = torch.eye(4, dtype=F64)
    pm = PointMap(voxel=0.01)
    pm.integrate(fr, T)  # warm map: later frames mostly hit existing voxels
    t_int = _median_time(lambda: pm.integrate(fr, T), repeats)
    pm_empty_t = _median_time(lambda: PointMap(voxel=0.01).integrate(fr, T), repeats)
    t_carve = _median_time(lambda: pm.carve(fr.depth, K, T), repeats)
    from env3d_torch.camera import unproject

    pts = unproject(fr)[0].reshape(3, -1).T[fr.valid.reshape(-1)].double().numpy()
    cols = fr.color[0].reshape(3, -1).T[fr.valid.reshape(-1)].double().numpy()

    def o3d_vds():
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pc.colors = o3d.utility.Vector3dVector(cols)
        return pc.voxel_down_sample(0.01)

    t_o3d = _median_time(o3d_vds, repeats)
    q = torch.rand(100000, 3) * 3
    t_occ = _median_time(lambda: pm.occupied(q), repeats)
    return {"points_per_frame": int(pts.shape[0]), "voxels": pm.num_voxels,
            "integrate_ms": t_int * 1e3, "integrate_new_map_ms": pm_empty_t * 1e3, "carve_ms": t_carve * 1e3,
            "occupied_100k_ms": t_occ * 1e3, "open3d_voxel_down_sample_ms": t_o3d * 1e3}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 500])
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/maps.json"))
    a = ap.parse_args(argv)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threads only add overhead on the shared CPU
    gk = gk_insert_times(a.sizes, a.repeats)
    pk = {f"threads_{n}": None for n in sorted({1, threads})}
    for n in sorted({1, threads}):
        torch.set_num_threads(n)
        pk[f"threads_{n}"] = pk_times(max(3, a.repeats // 2))
    torch.set_num_threads(threads)
    print("GK insertion per segment (ms, median)")
    print(f"{'entries':>8} {'merge':>8} {'cand.':>8} {'clip':>8} {'cpu':>8} {'min':>8} {'new':>8} {'cand.':>8} {'cpu':>8} {'min':>8}")
    for r in gk:
        print(f"{r['entries']:>8} {r['merge_ms']:>8.3f} {r['merge_candidates_ms']:>8.3f} {r['merge_clip_ms']:>8.3f} {r['merge_cpu_ms']:>8.3f} "
              f"{r['merge_min_ms']:>8.3f} {r['new_ms']:>8.3f} {r['new_candidates_ms']:>8.3f} {r['new_cpu_ms']:>8.3f} {r['new_min_ms']:>8.3f}")
    for name, d in pk.items():
        print(f"\nPK per 640x480 frame (ms, median), torch {name}")
        for k, v in d.items():
            print(f"  {k:32s} {v:10.2f}" if isinstance(v, float) else f"  {k:32s} {v:10d}")
    out = {"gk_insert": gk, "pk": pk, "gk_torch_threads": 1,
           "note": "shared 2-core CPU: wall timings noisy (2-4x pessimistic); *_cpu_ms = process CPU time"}
    p = pathlib.Path(a.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=2))
    print(f"\nwrote {p}")
    return out


if __name__ == "__main__":
    main()
