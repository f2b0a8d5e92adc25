"""Filter timings (SPEC 4.3; source Fig. 6.7, 6.10, 6.3.3), median of repeated runs.

1. time vs cloud size 40k-400k points (O(n) check, fitted exponent) for every filter, side by side
   with Open3D ``remove_statistical_outlier`` (the SAF of the source);
2. speckle filter vs Open3D SOR on the same 640x480 frame (speedup; target >= 50x), with the
   connected-components backends (OpenCV, scipy.ndimage, torch label propagation) and the same
   split grid labelled by kornia's ``connected_components`` as a torch peer;
3. ToF cascade (jump edge -> amplitude -> speckle) at 204x204 for B = 1/4/8 (per frame; target
   <= 5 ms, B=8 per frame no worse than B=1); speckle at 640x480 for B = 1/4/8.

The CPU is shared with other jobs while this runs: timings can be 2-4x pessimistic.

Usage: ``.venv/bin/python benchmarks/bench_filters.py [--repeats 7] [--threads 1]``; prints tables and
writes ``benchmarks/results/filters.json``.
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
sys.path.insert(0, str(ROOT / "scripts"))

from env3d_torch.filters import (  # noqa: E402
    _speckle_joins,
    amplitude_filter,
    filter_depth,
    jump_edge_filter,
    passthrough_filter,
    speckle_filter,
    statistical_outlier_filter,
)
from env3d_torch.frames import Frames  # noqa: E402
from eval_filters import o3d_sor, rates, tof_room, wall_speckle_scene  # noqa: E402


MINS: dict = {}
CPU: dict = {}  # minimum process CPU time (all threads) per key, ms


def timeit(fn, repeats: int, warmup: int = 1, key: str | None = None) -> float:
    """Median wall time in ms (the minimum goes to ``MINS[key]``: on a loaded CPU it is the
    better estimate of the cost, the median includes time slices lost to other jobs)."""
    for _ in range(warmup):
        fn()
    ts, cs = [], []
    for _ in range(repeats):
        c = time.process_time()
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    if key is not None:
        MINS[key] = 1e3 * min(ts)
        CPU[key] = 1e3 * min(cs)
    return 1e3 * statistics.median(ts)


def o3d_sor_timer(depth, K, nb=20, ratio=2.0):
    import open3d as o3d

    from env3d_torch.camera import unproject_depth

    P = unproject_depth(depth, K)[0].permute(1, 2, 0).reshape(-1, 3)
    P = P[(depth[0, 0] > 0).reshape(-1)].double().numpy()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    return lambda: pc.remove_statistical_outlier(nb_neighbors=nb, std_ratio=ratio)


def kornia_cc_timer(depth, K):
    """kornia.contrib.connected_components on the same split grid (8-connectivity is exact on it:
    diagonal cells of the grid are always 0 or share a joined pixel)."""
    import kornia

    G = _speckle_joins(depth, K, 0.2)[0]
    g = G[:1].float()[:, None]
    it = int(max(g.shape[-2:]) * 2)
    return lambda: kornia.contrib.connected_components(g, num_iterations=it)


def table(title, rows, cols):
    print(f"\n{title}")
    print("  ".join(f"{c:>14}" for c in cols))
    for r in rows:
        print("  ".join(f"{r[c]:>14.4g}" if isinstance(r[c], float) else f"{str(r[c]):>14}" for c in cols))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="torch / OpenCV threads (1: on a loaded shared CPU, 2 threads spin-wait and inflate times up to 100x)")
    ap.add_argument("--no-kornia", action="store_true", help="skip the (slow) kornia CC peer")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "filters.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        import cv2

        cv2.setNumThreads(args.threads)
    except ImportError:  # pragma: no cover
        pass
    R = args.repeats
    out: dict = {"threads": args.threads, "repeats": R, "note": "shared 2-core CPU; timings noisy (2-4x pessimistic)"}

    # ------------------------------------------------------------- 1. time vs cloud size
    rows, mrows, crows = [], [], []
    for n in (40_000, 100_000, 200_000, 300_000, 400_000):
        W = int(round(math.sqrt(n * 4 / 3)))
        H = int(round(n / W))
        d, K, _ = wall_speckle_scene(H, W, seed=1)
        amp = torch.full_like(d, 0.5)
        row = {"n": H * W, "size": f"{W}x{H}"}
        row["passthrough"] = timeit(lambda: passthrough_filter(d), R, key="passthrough")
        row["amplitude"] = timeit(lambda: amplitude_filter(d, amp), R, key="amplitude")
        row["jump_edge"] = timeit(lambda: jump_edge_filter(d, K), R, key="jump_edge")
        row["speckle"] = timeit(lambda: speckle_filter(d, K), R, key="speckle")
        row["sor_ordered"] = timeit(lambda: statistical_outlier_filter(d, K), max(3, R // 2), key="sor_ordered")
        row["open3d_sor"] = timeit(o3d_sor_timer(d, K), 3, key="open3d_sor")
        rows.append(row)
        mrows.append({"n": row["n"], "size": row["size"], **dict(MINS)})
        crows.append({"n": row["n"], "size": row["size"], **dict(CPU)})
        print(f"  n={H * W}: speckle {row['speckle']:.1f} ms, open3d {row['open3d_sor']:.1f} ms", flush=True)
    cols = ["n", "size", "passthrough", "amplitude", "jump_edge", "speckle", "sor_ordered", "open3d_sor"]
    table("time [ms] vs cloud size (median)", rows, cols)
    table("time [ms] vs cloud size (minimum of the repeats)", mrows, cols)
    table("CPU time [ms] vs cloud size (minimum process time, all threads)", crows, cols)
    ns = np.array([r["n"] for r in rows], dtype=float)
    expo, expo_min, expo_cpu = {}, {}, {}
    for c in cols[2:]:
        expo_cpu[c] = float(np.polyfit(np.log(ns), np.log(np.array([r[c] for r in crows])), 1)[0])
        expo[c] = float(np.polyfit(np.log(ns), np.log(np.array([r[c] for r in rows])), 1)[0])
        expo_min[c] = float(np.polyfit(np.log(ns), np.log(np.array([r[c] for r in mrows])), 1)[0])
    print("fitted exponent t ~ n^a (median): " + ", ".join(f"{c} {a:.2f}" for c, a in expo.items()))
    print("fitted exponent t ~ n^a (min):    " + ", ".join(f"{c} {a:.2f}" for c, a in expo_min.items()))
    print("fitted exponent t ~ n^a (cpu):    " + ", ".join(f"{c} {a:.2f}" for c, a in expo_cpu.items()))
    out["vs_size"] = {"rows": rows, "rows_min": mrows, "rows_cpu": crows, "exponent": expo, "exponent_min": expo_min,
                      "exponent_cpu": expo_cpu}

    # ------------------------------------------------------------- 2. speckle vs Open3D, 640x480
    d, K, noise = wall_speckle_scene(480, 640, seed=0)
    valid = d > 0
    r2 = {}
    MINS.clear()
    r2["speckle_opencv"] = timeit(lambda: speckle_filter(d, K, backend="opencv"), 3 * R, key="speckle_opencv")
    r2["speckle_scipy"] = timeit(lambda: speckle_filter(d, K, backend="scipy"), R, key="speckle_scipy")
    r2["speckle_torch"] = timeit(lambda: speckle_filter(d, K, backend="torch"), 3, key="speckle_torch")
    r2["jump_edge"] = timeit(lambda: jump_edge_filter(d, K), R, key="jump_edge")
    r2["sor_ordered_k8"] = timeit(lambda: statistical_outlier_filter(d, K), 3, key="sor_ordered_k8")
    r2["open3d_sor_nb20"] = timeit(o3d_sor_timer(d, K, 20, 2.0), 5, key="open3d_sor_nb20")
    r2["open3d_sor_nb8"] = timeit(o3d_sor_timer(d, K, 8, 1.0), 5, key="open3d_sor_nb8")
    m2 = dict(MINS)
    c2 = dict(CPU)
    acc = {
        "speckle d_th=0.05": rates(speckle_filter(d, K, d_th=0.05)[1], noise, valid),
        "speckle d_th=0.1": rates(speckle_filter(d, K, d_th=0.1)[1], noise, valid),
        "speckle d_th=0.2": rates(speckle_filter(d, K, d_th=0.2)[1], noise, valid),
        "open3d nb20 r0.5": rates(o3d_sor(d, K, 20, 0.5)[0], noise, valid),
        "open3d nb20 r1.0": rates(o3d_sor(d, K, 20, 1.0)[0], noise, valid),
        "open3d nb20 r2.0": rates(o3d_sor(d, K, 20, 2.0)[0], noise, valid),
    }
    speedup = r2["open3d_sor_nb20"] / r2["speckle_opencv"]
    speedup_min = m2["open3d_sor_nb20"] / m2["speckle_opencv"]
    speedup_cpu = c2["open3d_sor_nb20"] / c2["speckle_opencv"]
    table("640x480 frame: time [ms] (wall median, wall min, min process CPU time over all threads)",
          [{"method": k, "median_ms": v, "min_ms": m2[k], "cpu_ms": c2[k]} for k, v in r2.items()],
          ["method", "median_ms", "min_ms", "cpu_ms"])
    table("640x480 frame: accuracy on the same frame", [{"method": k, **v} for k, v in acc.items()], ["method", "tp", "fp"])
    print(f"speckle (opencv) vs Open3D SOR nb20: {speedup:.0f}x faster by wall medians, {speedup_min:.0f}x by wall "
          f"minima, {speedup_cpu:.0f}x by CPU time (target >= 50x)")
    out["frame_640x480"] = {"ms": r2, "min_ms": m2, "cpu_ms": c2, "accuracy": acc, "speedup_vs_open3d_nb20": speedup,
                            "speedup_vs_open3d_nb20_min": speedup_min, "speedup_vs_open3d_nb20_cpu": speedup_cpu}

    # ------------------------------------------------------------- 2b. a real Kinect frame (TUM fr1/rpy), if present
    try:
        from env3d_torch import data_root

        droot = data_root()
        pngs = sorted((droot / "tum_fr1_rpy" / "depth").glob("*.png")) if droot is not None else []
    except Exception:  # pragma: no cover
        pngs = []
    if pngs:
        import cv2

        raw = cv2.imread(str(pngs[200 if len(pngs) > 200 else 0]), cv2.IMREAD_UNCHANGED)
        Kt = torch.tensor([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
        ft = Frames.from_depth(raw, Kt, depth_scale=5000.0)
        MINS.clear()
        CPU.clear()
        rt = {
            "speckle": timeit(lambda: speckle_filter(ft.depth, ft.K), 3 * R, key="speckle"),
            "passthrough": timeit(lambda: passthrough_filter(ft.depth), R, key="passthrough"),
            "open3d_sor_nb20": timeit(o3d_sor_timer(ft.depth, ft.K, 20, 2.0), 5, key="open3d_sor_nb20"),
        }
        frac = {
            "speckle": float(speckle_filter(ft.depth, ft.K)[1].sum()) / max(1, int(ft.valid.sum())),
            "open3d_sor_nb20": float(o3d_sor(ft.depth, ft.K, 20, 2.0)[0].sum()) / max(1, int(ft.valid.sum())),
        }
        table(f"real TUM frame {pngs[200 if len(pngs) > 200 else 0].name} ({int(ft.valid.sum())} points): time [ms]",
              [{"method": k, "median_ms": v, "min_ms": MINS[k], "cpu_ms": CPU[k], "removed": frac.get(k, float("nan"))}
               for k, v in rt.items()], ["method", "median_ms", "min_ms", "cpu_ms", "removed"])
        out["tum_frame"] = {"file": pngs[200 if len(pngs) > 200 else 0].name, "ms": rt, "min_ms": dict(MINS),
                            "cpu_ms": dict(CPU), "removed_fraction": frac}

    # ------------------------------------------------------------- 3. batches
    fr, _, _ = tof_room(frames=8, seed=0)
    rows3 = []
    for B in (1, 4, 8):
        f = fr[slice(0, B)]
        ms = timeit(lambda: filter_depth(f, "tof"), 3 * R, key="c")
        rows3.append({"what": "tof cascade 204x204", "B": B, "ms_total": ms, "ms_per_frame": ms / B,
                      "min_per_frame": MINS["c"] / B, "cpu_per_frame": CPU["c"] / B})
    if not args.no_kornia:  # torch peer for the labelling step, same split grid, 204x204 frame
        try:
            ms = timeit(kornia_cc_timer(fr.depth[:1], fr.K[:1]), 1, warmup=0, key="c")
            rows3.append({"what": "kornia CC (split grid) 204x204", "B": 1, "ms_total": ms, "ms_per_frame": ms,
                          "min_per_frame": MINS["c"], "cpu_per_frame": CPU["c"]})
            ms = timeit(lambda: speckle_filter(fr.depth[:1], fr.K[:1], backend="torch"), 3, key="c")
            rows3.append({"what": "speckle torch backend 204x204", "B": 1, "ms_total": ms, "ms_per_frame": ms,
                          "min_per_frame": MINS["c"], "cpu_per_frame": CPU["c"]})
        except Exception as e:  # pragma: no cover
            print(f"kornia peer skipped: {e}")
    d8 = torch.cat([wall_speckle_scene(480, 640, seed=s)[0] for s in range(8)])
    K8 = K.expand(8, 3, 3)
    for B in (1, 4, 8):
        ms = timeit(lambda: speckle_filter(d8[:B], K8[:B]), R, key="c")
        rows3.append({"what": "speckle 640x480", "B": B, "ms_total": ms, "ms_per_frame": ms / B,
                      "min_per_frame": MINS["c"] / B, "cpu_per_frame": CPU["c"] / B})
    table("batches: time [ms] (wall median; wall min and min CPU time per frame)", rows3,
          ["what", "B", "ms_total", "ms_per_frame", "min_per_frame", "cpu_per_frame"])
    out["batches"] = rows3

    # interleaved: one batched call vs the same B frames one by one, alternating, so that both
    # see the same machine load (the sequential table above is biased by load changes)
    def interleave(batched, singles, n):
        wb, ws, cb, cs = [], [], [], []
        for _ in range(n):
            for fn, w, c in ((batched, wb, cb), (singles, ws, cs)):
                c0, t0 = time.process_time(), time.perf_counter()
                fn()
                w.append(time.perf_counter() - t0)
                c.append(time.process_time() - c0)
        return wb, ws, cb, cs

    rows4 = []
    for what, B, batched, singles, n in (
        ("tof cascade 204x204", 8, lambda: filter_depth(fr, "tof"), lambda: [filter_depth(fr[i], "tof") for i in range(8)], 5 * R),
        ("speckle 640x480", 8, lambda: speckle_filter(d8, K8), lambda: [speckle_filter(d8[i:i + 1], K8[i:i + 1]) for i in range(8)], 2 * R),
    ):
        batched(), singles()
        wb, ws, cb, cs = interleave(batched, singles, n)
        rows4.append({"what": what, "B": B,
                      "batched_med": 1e3 * statistics.median(wb) / B, "one_by_one_med": 1e3 * statistics.median(ws) / B,
                      "batched_cpu": 1e3 * min(cb) / B, "one_by_one_cpu": 1e3 * min(cs) / B})
    table("batch of 8 vs the same 8 frames one by one, interleaved: ms per frame (wall median; min CPU)", rows4,
          ["what", "B", "batched_med", "one_by_one_med", "batched_cpu", "one_by_one_cpu"])
    out["batch_vs_single_interleaved"] = rows4

    p = pathlib.Path(args.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=1))
    print(f"\nwrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
