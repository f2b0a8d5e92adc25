"""Benchmark of the normal estimators (SPEC 4.2, Table 6.2) against Open3D and kornia.

Three parts, all medians of repeated runs in the same process:

1. one real 640x480 TUM frame (fr1_rpy, frame 200): NNB / integral / PCA vs Open3D
   ``estimate_normals`` (KNN 30) and kornia ``depth_to_normals``, with ratios;
2. time vs cloud size, 40k-400k points (the TUM frame resized, nearest): must grow O(n);
3. per-frame time of NNB at batch sizes 1, 4 and 8.

NNB runs twice: the default (frames >= 100k pixels without autograd use the torch.compile fast
path, see ``env3d_torch/_compile.py``) and eager (``ENV3D_COMPILE=0``). Every entry records the wall
median and the median process CPU time (``time.process_time``, all threads): on the loaded shared
CPU the CPU time is the steadier figure. The first (compiling) call is timed separately.

Prints a table and writes ``benchmarks/results/normals.json``. The CPU is shared with other jobs
while this runs: ``load_avg`` is recorded, and figures can be 2-4x pessimistic.

    .venv/bin/python benchmarks/bench_normals.py [--reps 7] [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _timing import median_time, wall_cpu  # noqa: E402
import torch
import torch.nn.functional as F

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch import Frames, data_root  # noqa: E402
from env3d_torch.normals import normals  # noqa: E402

TUM_K = (517.3, 516.5, 318.6, 255.3)


def eager(f):
    """``f`` run with the compiled fast paths disabled (``ENV3D_COMPILE=0``)."""
    def g():
        old = os.environ.get("ENV3D_COMPILE")
        os.environ["ENV3D_COMPILE"] = "0"
        try:
            return f()
        finally:
            if old is None:
                del os.environ["ENV3D_COMPILE"]
            else:
                os.environ["ENV3D_COMPILE"] = old
    return g




def load_frame(index: int = 200) -> tuple[np.ndarray, np.ndarray, str]:
    """Depth (metres) and K of a TUM frame, or a synthetic room when the data is absent."""
    root = data_root() / "tum_fr1_rpy"
    K = np.array([[TUM_K[0], 0, TUM_K[2]], [0, TUM_K[1], TUM_K[3]], [0, 0, 1]], np.float32)
    if (root / "depth.txt").exists():
        from PIL import Image

        rows = [l.split() for l in (root / "depth.txt").read_text().splitlines() if l.strip() and not l.startswith("#")]
        z = np.array(Image.open(root / rows[index][1])).astype(np.float32) / 5000.0
        return z, K, f"tum_fr1_rpy frame {index}"
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    r = render(make_preset("office", "near", seed=0), H=480, W=640)
    z = structured_light_noise(r.depth, torch.Generator().manual_seed(0))[0, 0].numpy()
    return z, r.K[0].numpy().astype(np.float32), "synthetic office (TUM data absent)"


def o3d_cloud(z: np.ndarray, K: np.ndarray):
    import open3d as o3d

    H, W = z.shape
    v, u = np.mgrid[0:H, 0:W]
    X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)[z > 0]
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X.astype(np.float64)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--o3d-reps", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="fewer sizes and repetitions")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "normals.json"))
    A = ap.parse_args()
    import kornia
    import open3d as o3d

    reps = 3 if A.quick else A.reps
    z, K, src = load_frame()
    fr = Frames.from_depth(z[None], K[None])
    res: dict = {
        "source": src, "torch": torch.__version__, "open3d": o3d.__version__, "kornia": kornia.__version__,
        "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
        "torch_threads_default": torch.get_num_threads(), "load_avg_start": os.getloadavg(),
    }

    # ---- 1. one 640x480 frame, side by side
    pc = o3d_cloud(z, K)
    Kt = fr.K
    def kornia_1t():
        old = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            kornia.geometry.depth.depth_to_normals(fr.depth, Kt)
        finally:
            torch.set_num_threads(old)

    t0 = time.perf_counter()
    normals(fr, method="nnb")
    res["nnb_first_call_s"] = time.perf_counter() - t0  # includes compiling (or loading the inductor cache)
    runs = {
        "nnb": lambda: normals(fr, method="nnb"),
        "nnb eager (ENV3D_COMPILE=0)": eager(lambda: normals(fr, method="nnb")),
        "nnb (2 threads)": lambda: normals(fr, method="nnb", num_threads=2),
        "integral": lambda: normals(fr, method="integral"),
        "pca": lambda: normals(fr, method="pca"),
        "kornia depth_to_normals (1 thread)": kornia_1t,
        "kornia depth_to_normals": lambda: kornia.geometry.depth.depth_to_normals(fr.depth, Kt),
        "open3d estimate_normals KNN30": lambda: pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30)),
    }
    slow = {"pca", "open3d estimate_normals KNN30", "nnb (2 threads)", "kornia depth_to_normals"}
    # interleaved rounds: every method sees the same (drifting) machine load
    times: dict = {k: [] for k in runs}
    cpus: dict = {k: [] for k in runs}
    for f in runs.values():
        f()
    for i in range(reps):
        for k, f in runs.items():
            if k in slow and i >= max(3, A.o3d_reps):
                continue
            c = time.process_time()
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
            cpus[k].append(time.process_time() - c)
    rows = {k: float(np.median(v)) for k, v in times.items()}
    t_o3d = rows["open3d estimate_normals KNN30"]
    res["frame_640x480"] = {k: {"ms": v * 1e3, "cpu_ms": float(np.median(cpus[k])) * 1e3, "open3d_over_this": t_o3d / v}
                            for k, v in rows.items()}
    res["n_points_valid"] = int((z > 0).sum())

    # ---- 2. time vs size (nearest-resized frame)
    sizes = [(180, 240), (300, 400), (480, 640), (548, 730)] if not A.quick else [(180, 240), (480, 640)]
    sweep = []
    zt = torch.from_numpy(z)[None, None]
    for (h, w) in sizes:
        zs = F.interpolate(zt, size=(h, w), mode="nearest")[0, 0].numpy()
        Ks = K.copy()
        Ks[0] *= w / 640
        Ks[1] *= h / 480
        frs = Frames.from_depth(zs[None], Ks[None])
        pcs = o3d_cloud(zs, Ks)
        row = {"H": h, "W": w, "n": h * w}
        normals(frs, method="nnb")  # compile outside the timing
        row["nnb_ms"] = median_time(lambda: normals(frs, method="nnb"), reps) * 1e3
        row["nnb_eager_ms"] = median_time(eager(lambda: normals(frs, method="nnb")), reps) * 1e3
        row["integral_ms"] = median_time(lambda: normals(frs, method="integral"), max(3, reps // 2)) * 1e3
        row["pca_ms"] = median_time(lambda: normals(frs, method="pca"), 3) * 1e3
        row["open3d_ms"] = median_time(lambda: pcs.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30)), A.o3d_reps) * 1e3
        sweep.append(row)
    res["size_sweep"] = sweep
    ns = np.array([r["n"] for r in sweep], float)
    for key in ("nnb_ms", "nnb_eager_ms", "integral_ms", "pca_ms", "open3d_ms"):
        ts = np.array([r[key] for r in sweep])
        res.setdefault("scaling_exponent", {})[key] = float(np.polyfit(np.log(ns), np.log(ts), 1)[0])

    # ---- 3. batch sizes
    batch = []
    for Bn in (1, 4, 8):
        frb = Frames.from_depth(np.repeat(z[None], Bn, 0), K[None])
        t, c = wall_cpu(lambda: normals(frb, method="nnb"), max(3, reps // 2))
        te, ce = wall_cpu(eager(lambda: normals(frb, method="nnb")), max(3, reps // 2))
        batch.append({"B": Bn, "ms_per_frame": t * 1e3 / Bn, "cpu_ms_per_frame": c * 1e3 / Bn,
                      "eager_ms_per_frame": te * 1e3 / Bn, "eager_cpu_ms_per_frame": ce * 1e3 / Bn})
    res["batch"] = batch
    res["load_avg_end"] = os.getloadavg()

    # ---- report
    print(f"normals benchmark on {src} ({res['n_points_valid']} valid points), load avg {res['load_avg_start'][0]:.1f}")
    print(f"first NNB call (compile or cache load): {res['nnb_first_call_s']:.1f} s")
    print(f"{'method':40s} {'wall ms':>9s} {'CPU ms':>8s} {'Open3D/this':>12s}")
    for k, v in res["frame_640x480"].items():
        print(f"{k:40s} {v['ms']:9.1f} {v['cpu_ms']:8.1f} {v['open3d_over_this']:12.1f}")
    print("\nsize sweep (wall ms):")
    print(f"{'H x W':>10s} {'points':>8s} {'nnb':>8s} {'eager':>8s} {'integral':>9s} {'pca':>8s} {'open3d':>8s}")
    for r in sweep:
        print(f"{r['H']:4d}x{r['W']:<5d} {r['n']:8d} {r['nnb_ms']:8.1f} {r['nnb_eager_ms']:8.1f} {r['integral_ms']:9.1f} "
              f"{r['pca_ms']:8.1f} {r['open3d_ms']:8.1f}")
    print("log-log slope (1 = O(n)):", {k: round(v, 2) for k, v in res["scaling_exponent"].items()})
    print("\nbatch (ms per frame, wall / CPU):")
    for b in batch:
        print(f"  B={b['B']}: nnb {b['ms_per_frame']:.1f} / {b['cpu_ms_per_frame']:.1f}, "
              f"eager {b['eager_ms_per_frame']:.1f} / {b['eager_cpu_ms_per_frame']:.1f}")
    out = pathlib.Path(A.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
