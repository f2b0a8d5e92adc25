"""Benchmark registration: ms per 640x480 pair and peak memory, batch 1/4/8(/16), ICP, FRIR,
FRIR+ICP, side by side with Open3D point-to-plane ICP and GICP in the same run.

Usage (from the repo root):
    .venv/bin/python benchmarks/bench_registration.py [--reps 5] [--pairs 16]
Uses TUM fr1_rpy frames when the data is present, else a synthetic kitchen sequence.
Prints a table and writes benchmarks/results/registration.json.
Timings: median of --reps runs, wall clock and process CPU time (``time.process_time``; the
shared 2-core CPU makes wall times noisy, 2-4x pessimistic; CPU time is less affected).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import sys
import tracemalloc

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _timing import package_at, wall_cpu  # noqa: E402

from env3d_torch import Frames, data_root  # noqa: E402
from env3d_torch.registration import register  # noqa: E402


def load(n: int):
    root = data_root() / "tum_fr1_rpy"
    if (root / "depth.txt").exists():
        from PIL import Image
        from env3d_torch.data.tum import read_file_list

        deps = read_file_list(root / "depth.txt")[:n + 1]
        Z = np.stack([np.array(Image.open(root / f[0])).astype(np.float32) / 5000.0 for _, f in deps])
        K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
        return Z, K, "tum_fr1_rpy"
    from env3d_torch.data.synthetic import make_preset, render_sequence

    fr, _ = render_sequence(make_preset("kitchen"), "pan_tilt", n=n + 1, sensor="structured_light",
                            generator=torch.Generator().manual_seed(0))
    return fr.depth[:, 0].numpy(), fr.K[0].numpy(), "synthetic kitchen pan_tilt"


def median_ms(f, reps: int, per: int) -> tuple[float, float]:
    """(wall, CPU) milliseconds per item: medians over ``reps`` runs of ``f`` (after one warm-up)."""
    w, c = wall_cpu(f, reps)
    return w * 1e3 / per, c * 1e3 / per


def peak_mb(f) -> float:
    """Peak traced Python/NumPy allocation (MB) during f; torch CPU tensors are not traced by
    tracemalloc, so the ru_maxrss delta is reported alongside."""
    tracemalloc.start()
    f()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2 ** 20


def torch_peak_mb(f) -> float:
    """Peak bytes of torch CPU allocations during f via the profiler's memory accounting."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        f()
    cur = peak = 0
    events = sorted((e for e in prof.events() if getattr(e, "cpu_memory_usage", 0)), key=lambda e: e.time_range.start)
    for e in events:
        cur += e.cpu_memory_usage
        peak = max(peak, cur)
    return peak / 2 ** 20


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--o3d-pairs", type=int, default=4)
    ap.add_argument("--baseline", default=None, metavar="REV",
                    help="also time the FRIR rows with env3d_torch/registration of this git revision (e.g. 0cdf4ba)")
    args = ap.parse_args()
    Z, K, src = load(args.pairs)
    rows = []
    methods = {"icp (default)": dict(method="icp"),
               "icp subsample (icp_subsample.yaml)": dict(method="icp", pyramid_first="subsample", curv_th=None,
                                                           iterations=(3, 4, 6), degenerate_th=1e-3),
               "frir": dict(method="frir"),
               "frir (bounds 0.5 m/s, 1.5 rad/s)": dict(method="frir", v_max_t=0.5, v_max_r=1.5),
               "frir+icp": dict(method="frir+icp", frir=dict(v_max_t=0.5, v_max_r=1.5))}
    impls = {"": register}
    if args.baseline:
        impls[f"baseline {args.baseline}: "] = package_at(args.baseline, "registration").register
    for bs in (1, 4, 8, 16):
        if bs > args.pairs:
            continue
        for (prefix, reg_fn), (name, kw) in ((i, m) for i in impls.items() for m in methods.items()):
            if prefix and not name.startswith("frir"):
                continue
            name = prefix + name

            def run(bs=bs, kw=kw, register=reg_fn):
                for s in range(0, args.pairs, bs):
                    e = min(s + bs, args.pairs)
                    a = Frames.from_depth(Z[s:e], np.repeat(K[None], e - s, 0))
                    b = Frames.from_depth(Z[s + 1:e + 1], np.repeat(K[None], e - s, 0))
                    register(a, b, **kw)

            ms, cpu = median_ms(run, args.reps, args.pairs)
            a = Frames.from_depth(Z[:bs], np.repeat(K[None], bs, 0))
            b = Frames.from_depth(Z[1:bs + 1], np.repeat(K[None], bs, 0))
            ms_reg, cpu_reg = median_ms(lambda: reg_fn(a, b, **kw), args.reps, bs)
            rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            tp = torch_peak_mb(lambda: reg_fn(a, b, **kw))
            rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            rows.append(dict(method=name, batch=bs, ms_per_pair_incl_frames=ms, ms_per_pair_register=ms_reg,
                             cpu_ms_per_pair_incl_frames=cpu, cpu_ms_per_pair_register=cpu_reg,
                             torch_peak_MB_per_batch=tp, torch_peak_MB_per_pair=tp / bs, maxrss_growth_MB=(rss1 - rss0) / 1024))
    # Open3D in the same run (the check's preprocessing: 1 cm voxels, hybrid normals, 40 iterations)
    import open3d as o3d

    from scripts.eval_registration import o3d_cloud_maker

    H, W = Z.shape[1:]
    cloud = o3d_cloud_maker(K, H, W)

    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(max_iteration=40)
    for name, fn in (("open3d point-to-plane ICP", lambda s, t: reg.registration_icp(s, t, 0.05, np.eye(4), reg.TransformationEstimationPointToPlane(), crit)),
                     ("open3d GICP", lambda s, t: reg.registration_generalized_icp(s, t, 0.05, np.eye(4), reg.TransformationEstimationForGeneralizedICP(), crit))):
        def run_o3d(fn=fn):
            for k in range(args.o3d_pairs):
                fn(cloud(Z[k + 1]), cloud(Z[k]))

        ms, cpu = median_ms(run_o3d, max(1, args.reps // 2), args.o3d_pairs)
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        pk = peak_mb(lambda: fn(cloud(Z[1]), cloud(Z[0])))
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        rows.append(dict(method=name, batch=1, ms_per_pair_incl_frames=ms, ms_per_pair_register=ms,
                         cpu_ms_per_pair_incl_frames=cpu, cpu_ms_per_pair_register=cpu,
                         torch_peak_MB_per_batch=float("nan"), torch_peak_MB_per_pair=float("nan"),
                         tracemalloc_peak_MB=pk, maxrss_growth_MB=(rss1 - rss0) / 1024))
    loadavg = os.getloadavg()
    print(f"\n## registration, 640x480 pairs ({src}), median of {args.reps} runs, torch threads during register: 1, load average {loadavg[0]:.1f}")
    print("| method | batch | wall ms/pair (incl. Frames.from_depth) | wall ms/pair (register only) | "
          "CPU ms/pair (incl.) | CPU ms/pair (register only) | peak torch MB / pair |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['method']} | {r['batch']} | {r['ms_per_pair_incl_frames']:.1f} | {r['ms_per_pair_register']:.1f} | "
              f"{r['cpu_ms_per_pair_incl_frames']:.1f} | {r['cpu_ms_per_pair_register']:.1f} | {r['torch_peak_MB_per_pair']:.1f} |")
    print("(Open3D: CPU time is summed over its OpenMP threads; ours: register runs on 1 torch thread)")
    p = ROOT / "benchmarks" / "results" / "registration.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps({"source": src, "reps": args.reps, "pairs": args.pairs, "rows": rows, "loadavg": loadavg,
                             "note": "shared 2-core CPU, other engineers running: wall timings noisy (2-4x pessimistic); cpu_* = process CPU time"}, indent=1))
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
