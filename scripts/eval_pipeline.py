"""Evaluation of the whole pipeline (dissertation 7.1-7.3 analogues, issue #6).

1. Per-stage timing (Table 7.2 analogue) at 640x480: the synthetic kitchen pan/tilt sweep
   (structured-light noise) and TUM fr1/rpy (the check's settings), through ``env3d run`` /
   ``runner.run_sequence`` with the default configuration.
2. Offline batch mode at 320x240 (synthetic kitchen): frames per second.
3. Point map alone at full rate (A3): filters + registration + point map on TUM.
4. Data reduction (raw clouds vs point map vs geometric map bytes) and the differential
   geometric-map bandwidth at 2 Hz (Table 7.1 analogue).
5. The requirement table (Table 7.3, A1-A14 of SPEC 2): our figure per row next to the
   source's, taken from this run and from the other stages' results
   (``benchmarks/results/*.json``) where they exist.

    .venv/bin/python scripts/eval_pipeline.py [--tum-frames 200] [--kitchen-frames 30] [--small-frames 30]

Prints tables and writes ``benchmarks/results/eval_pipeline.json``. Timings come from whatever
CPU this runs on; on the shared 2-core machine they are pessimistic (other jobs compete), so the
CPU time per frame (``time.process_time``) is reported too.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from env3d_torch.cli import load_config  # noqa: E402
from env3d_torch.runner import run_sequence  # noqa: E402

RES = ROOT / "benchmarks" / "results"
TUM_K = "[517.3,516.5,318.6,255.3]"


def run(name: str, overrides: list[str]) -> dict:
    out = tempfile.mkdtemp(prefix=f"eval_pipeline_{name}_")
    cfg = load_config(overrides + [f"out={out}", "pipeline.save_images=0"])
    print(f"\n== {name}: {' '.join(overrides)}")
    t = time.perf_counter()
    s = run_sequence(cfg)
    s["eval_wall_s"] = time.perf_counter() - t
    s["out"] = out
    return s


def o3d_normals_ms(path: pathlib.Path) -> float | None:
    """Open3D KNN-30 normal estimation on the first TUM frame (the check's yardstick)."""
    try:
        import cv2
        import open3d as o3d
    except ImportError:
        return None
    rel = [l.split()[1] for l in (path / "depth.txt").read_text().splitlines() if l and not l.startswith("#")][0]
    z = cv2.imread(str(path / rel), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000.0
    fx, fy, cx, cy = 517.3, 516.5, 318.6, 255.3
    v, u = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
    pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)[z > 0]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    ts = []
    for _ in range(3):
        t = time.perf_counter()
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def load(name: str) -> dict:
    p = RES / f"{name}.json"
    return json.loads(p.read_text()) if p.is_file() else {}


def stage_table(runs: dict) -> str:
    stages = []
    for s in runs.values():
        for k in s["stages_ms_per_frame"]:
            if k not in stages:
                stages.append(k)
    names = list(runs)
    lines = ["| stage (ms/frame) | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in stages:
        lines.append(f"| {k} | " + " | ".join(f"{runs[n]['stages_ms_per_frame'].get(k, float('nan')):.1f}" for n in names) + " |")
    lines.append("| **wall ms/frame (end to end)** | " + " | ".join(f"**{runs[n]['ms_per_frame']:.1f}**" for n in names) + " |")
    lines.append("| CPU ms/frame | " + " | ".join(f"{runs[n].get('cpu_ms_per_frame', float('nan')):.1f}" for n in names) + " |")
    lines.append("| frames | " + " | ".join(str(runs[n]["n_frames"]) for n in names) + " |")
    return "\n".join(lines)


def reduction(s: dict) -> dict:
    raw = 12 * int(s.get("raw_points", 0))
    pk = 12 * int(s.get("point_map_voxels", 0))
    gk = int(s["sizes_bytes"].get("geometric_map_bin", 0))
    gkj = int(s["sizes_bytes"].get("geometric_map_json", 0))
    return {"raw_bytes": raw, "pk_bytes": pk, "gk_bin_bytes": gk, "gk_json_bytes": gkj,
            "pk_share": pk / max(raw, 1), "gk_share": gk / max(raw, 1),
            "gk_bytes_per_s_2hz": float(s.get("transfer_bytes_per_s", 0.0)),
            "entries": int(s.get("geometric_map_entries", 0)), "entries_by_class": s.get("entries_by_class", {})}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tum-frames", type=int, default=200)
    ap.add_argument("--kitchen-frames", type=int, default=30)
    ap.add_argument("--small-frames", type=int, default=30)
    A = ap.parse_args()
    from env3d_torch import data_root

    runs: dict[str, dict] = {}
    runs["kitchen 640x480"] = run("kitchen640", ["data=synthetic", f"data.n_frames={A.kitchen_frames}"])
    runs["kitchen 320x240 (batch)"] = run(
        "kitchen320", ["data=synthetic", f"data.n_frames={A.small_frames}", "data.height=240", "data.width=320",
                       "segmentation.s_min=38"])  # s_min 150 px at 640x480 -> a quarter
    tum = pathlib.Path(data_root()) / "tum_fr1_rpy"
    o3d_ms = None
    if (tum / "depth.txt").is_file():
        base = ["data=tum", f"data.path={tum}", "data.depth_scale=5000", f"data.intrinsics={TUM_K}",
                f"data.max_frames={A.tum_frames}"]
        runs["TUM fr1/rpy 640x480"] = run("tum", base)
        runs["TUM: filters+registration+PK (A3)"] = run(
            "tum_pk", base + ["pipeline.stages=[filters,registration,point_map]"])
        o3d_ms = o3d_normals_ms(tum)
    else:
        print(f"TUM fr1/rpy not found under {tum}: skipped")

    print("\n## Per-stage timing (Table 7.2 analogue)\n")
    print(stage_table(runs))
    small = runs["kitchen 320x240 (batch)"]
    fps = 1000.0 / small["ms_per_frame"]
    fps_cpu = 1000.0 / small["cpu_ms_per_frame"]
    print(f"\noffline batch mode 320x240: {fps:.1f} frames/s wall, {fps_cpu:.1f} frames/s by CPU time (target >= 15)")
    red = {k: reduction(v) for k, v in runs.items() if "A3" not in k}
    print("\n## Data reduction / bandwidth\n")
    print("| run | raw clouds | PK (1 cm, 3 x float32) | GK binary | GK JSON | GK entries | GK diff. at 2 Hz |")
    print("|---|---|---|---|---|---|---|")
    for k, r in red.items():
        print(f"| {k} | {r['raw_bytes'] / 1e6:.1f} MB | {r['pk_bytes'] / 1e6:.2f} MB ({100 * r['pk_share']:.2f} %) | "
              f"{r['gk_bin_bytes'] / 1e3:.1f} kB ({100 * r['gk_share']:.4f} %) | {r['gk_json_bytes'] / 1e3:.1f} kB | "
              f"{r['entries']} {r['entries_by_class']} | {r['gk_bytes_per_s_2hz'] / 1e3:.2f} kB/s |")

    # ---------------------------------------------------------------- requirement table
    reg = load("eval_registration")
    seg = load("eval_segmentation")
    maps = load("eval_maps")
    T = runs.get("TUM fr1/rpy 640x480")
    Tpk = runs.get("TUM: filters+registration+PK (A3)")
    K = runs["kitchen 640x480"]

    def g(d, *path, default=None):
        for p in path:
            if not isinstance(d, dict) or p not in d:
                return default
            d = d[p]
        return d

    icp_syn = g(reg, "synthetic", "standstill, structured-light noise | icp (default)", "ate_mm")
    icp_tum = g(reg, "tum_all_pairs", "icp (default)", "ate_mm")
    rmic = g(seg, "classification", "R_mic")
    rows = [
        ("A1", "point representation for collision checking", "voxel grid",
         f"sparse 1 cm voxel grid, {T['point_map_voxels'] if T else K['point_map_voxels']} voxels; PointMap.occupied() query"),
        ("A2", "accuracy 1 cm within 2 m", "registration abs. error < 0.3 cm",
         (f"ICP ATE {icp_syn:.2f} mm (synthetic standstill), " if icp_syn is not None else "")
         + (f"{icp_tum:.1f} mm (TUM pairs, eval_registration)" if icp_tum is not None else "")
         + (f"; this run ATE rmse {100 * T['ate_m']['rmse']:.1f} cm over {T['n_frames']} TUM frames" if T and "ate_m" in T else "")),
        ("A3", "point map at full sensor rate", "registration 0.02 s/frame",
         (f"filters+registration+PK {Tpk['ms_per_frame']:.0f} ms/frame wall ({Tpk['cpu_ms_per_frame']:.0f} CPU), "
          f"registration {Tpk['stages_ms_per_frame'].get('registration', 0):.0f} ms, PK {Tpk['stages_ms_per_frame'].get('point_map', 0):.0f} ms")
         if Tpk else "n/a (no TUM)"),
        ("A4", "changes enter the model", "grid + geometry map",
         "carving (every 8th frame, 1/4 of the voxels per carve, 2 misses): a removed object leaves the PK within "
         "~64 frames (2 s at 30 Hz); GK: unconfirmed entries pruned after 1 s; test_removed_object_is_carved"),
        ("A5", "separate, interpretable instances", "geometry map",
         f"kitchen: {K.get('geometric_map_entries')} entries with ids {K.get('entries_by_class')}"),
        ("A6", "whole model every 0.5 s or faster", "0.222 s per frame in total",
         f"{K['ms_per_frame']:.0f} ms/frame kitchen, " + (f"{T['ms_per_frame']:.0f} ms/frame TUM" if T else "")
         + " (all stages, GK every 15th frame = 2 Hz)"),
        ("A7", "streamable at 2 Hz below 1 Mbit/s", "differential GK: 10.5 kB/s",
         f"kitchen {K.get('transfer_bytes_per_s', 0) / 1e3:.2f} kB/s" + (f", TUM {T.get('transfer_bytes_per_s', 0) / 1e3:.1f} kB/s" if T else "")),
        ("A8", "operator interaction by id", "IDs in the map",
         "GeometricMap get/delete/move/relabel by id; apply_changes on the operator side (test_transfer)"),
        ("A9", "geometric information", "planes, cylinders", "planes (polygons with holes), cylinders (+ spheres in segmentation)"),
        ("A10", "geometry accurate, complete, classified", "see section 5",
         (f"classification R_mic {rmic:.3f} (eval_segmentation); " if rmic is not None else "")
         + "plane map 0.0027 rad / 1.4 mm, cylinder origin 2.8 mm (eval_maps)"),
        ("A11", "parameters usable for semantics", "e.g. table detection", "GeometricMap.horizontal_planes(height_range)"),
        ("A12", "robust to inaccurate robot pose", "registration", "ICP from identity / perturbed guesses (docs/results_registration.md)"),
        ("A13", "robust to sensor noise", "filters, registration, fusion",
         "structured-light noise in every synthetic run; fusion lowers plane errors 4-6x (docs/results_maps.md)"),
        ("A14", "modular, each step replaceable", "separate stages",
         "pipeline.stages list + one hydra group per stage; upstream torch.nn.Module"),
    ]
    print("\n## Requirements (Table 7.3 analogue)\n")
    print("| | requirement | source | ours |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} |")
    out = {
        "args": vars(A),
        "note": "shared 2-core CPU with other jobs running: wall times pessimistic; cpu_ms_per_frame = process CPU time",
        "load_avg": os.getloadavg(),
        "torch_threads": torch.get_num_threads(),
        "runs": runs,
        "offline_320x240_fps": {"wall": fps, "cpu": fps_cpu},
        "open3d_knn30_normals_ms": o3d_ms,
        "check_ratio_tum": (T["ms_per_frame"] / o3d_ms) if (T and o3d_ms) else None,
        "reduction": red,
        "requirements": [dict(zip(("id", "requirement", "source", "ours"), r)) for r in rows],
    }
    if o3d_ms:
        print(f"\nOpen3D KNN-30 normals on one TUM frame (same run): {o3d_ms:.0f} ms; TUM pipeline ratio {out['check_ratio_tum']:.2f} (check: <= 0.19)")
    RES.mkdir(parents=True, exist_ok=True)
    (RES / "eval_pipeline.json").write_text(json.dumps(out, indent=2, default=float))
    print(f"\nwrote {RES / 'eval_pipeline.json'}")


if __name__ == "__main__":
    main()
