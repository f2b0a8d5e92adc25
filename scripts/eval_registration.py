"""Evaluate registration: synthetic sequences (standstill, slow motion with structured-light noise,
perturbed pose guesses) and TUM fr1_rpy (RPE per frame and per second, ATE, the source's E_rel /
E_abs, error reduction vs no registration), side by side with Open3D point-to-point, point-to-plane,
GICP and RGB-D odometry on the same pairs.

Usage (from the repo root):
    .venv/bin/python scripts/eval_registration.py [--last 449] [--o3d-stride 10] [--synthetic-n 60]
Prints tables and writes benchmarks/results/eval_registration.json.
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

from env3d_torch import Frames, data_root  # noqa: E402
from env3d_torch.registration import register, rigid_fit, se3_exp  # noqa: E402
from env3d_torch.registration.odometry import chain_poses  # noqa: E402

D_BAR = 2.0  # m, the source's mean point distance for the rotation part of E (6.25)


# ----------------------------------------------------------------------------- metrics

def rel_errors(gt_T: np.ndarray, est_rel: np.ndarray, delta: int = 1):
    """gt_T (N,4,4) camera-to-world; est_rel (N-1,4,4) T_{k,k+1}. Errors of T_{k,k+delta}:
    translation (m) and rotation (rad) arrays (RPE, Sturm et al. 2012)."""
    est = chain_poses(torch.from_numpy(est_rel)).numpy()
    et, er = [], []
    for k in range(len(gt_T) - delta):
        G = np.linalg.inv(gt_T[k]) @ gt_T[k + delta]
        P = np.linalg.inv(est[k]) @ est[k + delta]
        E = np.linalg.inv(G) @ P  # (6.23)
        et.append(np.linalg.norm(E[:3, 3]))
        er.append(math.acos(max(-1.0, min(1.0, (np.trace(E[:3, :3]) - 1) / 2))))
    return np.array(et), np.array(er)


def ate(gt_T: np.ndarray, est_rel: np.ndarray) -> float:
    """RMSE (m) of camera positions after the best rigid alignment (no scale)."""
    est = chain_poses(torch.from_numpy(est_rel)).numpy()
    a = torch.from_numpy(gt_T[:, :3, 3])[None]
    b = torch.from_numpy(est[:, :3, 3])[None]
    T = rigid_fit(a, b)[0].numpy()
    p = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return float(np.sqrt(((p - gt_T[:, :3, 3]) ** 2).sum(1).mean()))


def summarize(gt_T: np.ndarray, est_rel: np.ndarray, rate: float) -> dict:
    et, er = rel_errors(gt_T, est_rel, 1)
    d = max(1, int(round(rate)))
    out = {"rpe_frame_mm": float(et.mean() * 1e3), "rpe_frame_deg": float(np.degrees(er.mean()))}
    if len(gt_T) > d:
        st, sr = rel_errors(gt_T, est_rel, d)
        out.update(rpe_s_mm=float(st.mean() * 1e3), rpe_s_deg=float(np.degrees(sr.mean())))
    out["ate_mm"] = ate(gt_T, est_rel) * 1e3
    # the source's relative error (6.26-6.28) and absolute error at the end (6.29-6.31), d_bar = 2 m
    out["E_rel_t_mm"] = float(et.mean() * 1e3)
    out["E_rel_r_mm"] = float(D_BAR * er.mean() * 1e3)
    out["E_rel_mm"] = out["E_rel_t_mm"] + out["E_rel_r_mm"]
    est = chain_poses(torch.from_numpy(est_rel)).numpy()
    Gn = np.linalg.inv(gt_T[0]) @ gt_T[-1]
    E = np.linalg.inv(Gn) @ est[-1]
    ang = math.acos(max(-1.0, min(1.0, (np.trace(E[:3, :3]) - 1) / 2)))
    out["E_abs_end_t_mm"] = float(np.linalg.norm(E[:3, 3]) * 1e3)
    out["E_abs_end_r_deg"] = float(math.degrees(ang))
    n = max(1, len(est_rel))
    out["E_abs_mm"] = float((np.linalg.norm(E[:3, 3]) + D_BAR * ang) * 1e3 / n)
    return out


def table(title: str, rows: dict, keys: list[str]) -> None:
    print(f"\n## {title}")
    print("| method | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(("%.3f" % r[k]) if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys) + " |")


# ----------------------------------------------------------------------------- our methods

ICP_FINE = dict(finest_level=1, n_levels=4, iterations=(3, 3, 6, 8), d_max=(0.05, 0.05, 0.1, 0.2), src_stride=1)
# configs/registration/icp_subsample.yaml: the former default (strided finest level, no crease gate)
ICP_SUBSAMPLE = dict(pyramid_first="subsample", curv_th=None, iterations=(3, 4, 6), degenerate_th=1e-3)
METHODS = {
    "icp (default)": dict(method="icp"),
    "icp subsample (icp_subsample.yaml, former default)": dict(method="icp", **ICP_SUBSAMPLE),
    "frir (source defaults)": dict(method="frir"),
    "frir (bounds 0.5 m/s, 1.5 rad/s)": dict(method="frir", v_max_t=0.5, v_max_r=1.5),
    "frir+icp": dict(method="frir+icp", frir=dict(v_max_t=0.5, v_max_r=1.5)),
    "frir+icp (source bounds)": dict(method="frir+icp"),
    "icp fine (320x240 target, 4 levels)": dict(method="icp", **ICP_FINE),
    "frir+icp fine": dict(method="frir+icp", frir=dict(v_max_t=0.5, v_max_r=1.5), icp=ICP_FINE),
}


def run_ours(fr: Frames, kw: dict, chunk: int = 16, init: torch.Tensor | None = None):
    N = fr.depth.shape[0]
    out, ts = [], []
    for s in range(0, N - 1, chunk):
        e = min(s + chunk, N - 1)
        a = Frames.from_depth(fr.depth[s:e], fr.K[s:e])
        b = Frames.from_depth(fr.depth[s + 1:e + 1], fr.K[s + 1:e + 1])
        t = time.perf_counter()
        r = register(a, b, init=None if init is None else init[s:e], **kw)
        ts.append((time.perf_counter() - t) / (e - s))
        out.append(r.T_ab.double().numpy())
    return np.concatenate(out), float(np.median(ts) * 1e3)


# ----------------------------------------------------------------------------- Open3D peers

def o3d_cloud_maker(K: np.ndarray, H: int, W: int):
    """The Open3D peers' preprocessing of one float32 depth image (metres): a cloud with 1 cm
    voxels and hybrid-radius normals (5 cm, 30 neighbours) oriented towards the camera."""
    import open3d as o3d

    Ki = o3d.camera.PinholeCameraIntrinsic(W, H, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def cloud(z):
        pc = o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(z), Ki, depth_scale=1.0, depth_trunc=5.0)
        pc = pc.voxel_down_sample(0.01)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(0.05, 30))
        pc.orient_normals_towards_camera_location()
        return pc

    return cloud


def o3d_pairs(Z: np.ndarray, K: np.ndarray, pairs: list[int], rgb: dict | None = None) -> dict:
    import open3d as o3d

    H, W = Z.shape[1:]
    Ki = o3d.camera.PinholeCameraIntrinsic(W, H, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    cloud = o3d_cloud_maker(K, H, W)

    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(max_iteration=40)
    res = {k: [] for k in ("o3d point-to-point", "o3d point-to-plane", "o3d GICP", "o3d RGB-D odometry (depth, gray)")}
    tms = {k: [] for k in res}
    if rgb:
        res["o3d RGB-D odometry (rgb)"] = []
        tms["o3d RGB-D odometry (rgb)"] = []
    gray = o3d.geometry.Image(np.full((H, W), 0.5, np.float32))
    for k in pairs:
        for name, est in (("o3d point-to-point", reg.TransformationEstimationPointToPoint()),
                          ("o3d point-to-plane", reg.TransformationEstimationPointToPlane())):
            t = time.perf_counter()
            r = reg.registration_icp(cloud(Z[k + 1]), cloud(Z[k]), 0.05, np.eye(4), est, crit)
            tms[name].append(time.perf_counter() - t)
            res[name].append(r.transformation)
        t = time.perf_counter()
        r = reg.registration_generalized_icp(cloud(Z[k + 1]), cloud(Z[k]), 0.05, np.eye(4),
                                             reg.TransformationEstimationForGeneralizedICP(), crit)
        tms["o3d GICP"].append(time.perf_counter() - t)
        res["o3d GICP"].append(r.transformation)
        opt = o3d.pipelines.odometry.OdometryOption()
        for name, cols in (("o3d RGB-D odometry (depth, gray)", (gray, gray)),
                           ("o3d RGB-D odometry (rgb)", None if not rgb or k not in rgb or k + 1 not in rgb else (rgb[k + 1], rgb[k]))):
            if name not in res:
                continue
            if cols is None:
                res[name].append(None)
                continue
            t = time.perf_counter()
            s_img = o3d.geometry.RGBDImage.create_from_color_and_depth(cols[0], o3d.geometry.Image(Z[k + 1]), depth_scale=1.0,
                                                                        depth_trunc=5.0, convert_rgb_to_intensity=True)
            t_img = o3d.geometry.RGBDImage.create_from_color_and_depth(cols[1], o3d.geometry.Image(Z[k]), depth_scale=1.0,
                                                                        depth_trunc=5.0, convert_rgb_to_intensity=True)
            ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(s_img, t_img, Ki, np.eye(4),
                                                                     o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(), opt)
            tms[name].append(time.perf_counter() - t)
            res[name].append(T if ok else np.eye(4))
    return {k: (v, float(np.median(tms[k]) * 1e3) if tms[k] else float("nan")) for k, v in res.items()}


def pair_errors(gt_T: np.ndarray, rel: list, pairs: list[int]):
    et, er = [], []
    for k, T in zip(pairs, rel):
        if T is None:
            continue
        G = np.linalg.inv(gt_T[k]) @ gt_T[k + 1]
        E = np.linalg.inv(G) @ T
        et.append(np.linalg.norm(E[:3, 3]))
        er.append(math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(E[:3, :3]) - 1) / 2)))))
    return float(np.mean(et) * 1e3) if et else float("nan"), float(np.mean(er)) if er else float("nan"), len(et)


# ----------------------------------------------------------------------------- TUM

def eval_tum(args, out: dict) -> None:
    root = data_root() / "tum_fr1_rpy"
    if not (root / "depth.txt").exists():
        print(f"TUM data missing under {root}: skipped")
        return
    from PIL import Image
    from env3d_torch.data.tum import read_file_list, read_tum_trajectory, nearest_poses

    deps = read_file_list(root / "depth.txt")[args.first:args.last + 1]
    ts = torch.tensor([t for t, _ in deps], dtype=torch.float64)
    Z = np.stack([np.array(Image.open(root / f[0])).astype(np.float32) / 5000.0 for _, f in deps])
    gts, gTs = read_tum_trajectory(root / "groundtruth.txt")
    gt_T = nearest_poses(ts, gts, gTs)[0].numpy()
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
    fr = Frames.from_depth(Z, np.repeat(K[None], len(Z), 0))
    rate = float(1.0 / np.median(np.diff(ts.numpy())))
    rows, per_pair = {}, {}
    none = np.repeat(np.eye(4)[None], len(Z) - 1, 0)
    rows["no registration"] = summarize(gt_T, none, rate)
    per_pair["no registration"] = none
    for name, kw in METHODS.items():
        est, ms = run_ours(fr, kw)
        rows[name] = summarize(gt_T, est, rate)
        rows[name]["ms_per_pair"] = ms
        per_pair[name] = est
    base = rows["no registration"]["E_rel_mm"]
    for r in rows.values():
        r["reduction_vs_none_pct"] = 100.0 * (1 - r["E_rel_mm"] / base)
    keys = ["rpe_frame_mm", "rpe_frame_deg", "rpe_s_mm", "rpe_s_deg", "ate_mm", "E_rel_mm", "E_abs_mm", "reduction_vs_none_pct", "ms_per_pair"]
    table(f"TUM fr1_rpy frames {args.first}-{args.last}: all {len(Z) - 1} consecutive pairs", rows, keys)
    out["tum_all_pairs"] = rows
    # perturbed pose guesses: ground truth relative pose perturbed by ~1 deg / 1 cm
    g = torch.Generator().manual_seed(0)
    G = torch.from_numpy(np.stack([np.linalg.inv(gt_T[k]) @ gt_T[k + 1] for k in range(len(Z) - 1)]))
    xi = torch.cat([torch.randn(len(G), 3, generator=g, dtype=torch.float64) * math.radians(1.0) / math.sqrt(3),
                    torch.randn(len(G), 3, generator=g, dtype=torch.float64) * 0.01 / math.sqrt(3)], 1)
    init = (se3_exp(xi) @ G).float()
    pr = {}
    e0 = [pair_errors(gt_T, list(init.double().numpy()), list(range(len(G))))]
    pr["pose guess itself (1 deg, 1 cm noise)"] = {"rpe_frame_mm": e0[0][0], "rpe_frame_deg": e0[0][1]}
    est, ms = run_ours(fr, dict(method="icp"), init=init)
    e = pair_errors(gt_T, list(est), list(range(len(G))))
    pr["icp from perturbed guess"] = {"rpe_frame_mm": e[0], "rpe_frame_deg": e[1], "ms_per_pair": ms}
    table("TUM fr1_rpy: perturbed pose guesses", pr, ["rpe_frame_mm", "rpe_frame_deg", "ms_per_pair"])
    out["tum_perturbed_guess"] = pr
    # side by side with Open3D on a subset of pairs (Open3D is slow)
    pairs = list(range(0, len(Z) - 1, args.o3d_stride))
    rgb = {}
    try:
        cols = read_file_list(root / "rgb.txt")
        ct = np.array([t for t, _ in cols])
        import open3d as o3d
        for k, t in enumerate(ts.numpy()):
            j = int(np.argmin(np.abs(ct - t)))
            if abs(ct[j] - t) < 0.02 and (root / cols[j][1][0]).exists():
                rgb[k] = o3d.io.read_image(str(root / cols[j][1][0]))
    except Exception as ex:  # colour is optional
        print("no colour:", ex)
    o3 = o3d_pairs(Z, K, pairs, rgb)
    side = {}
    for name in per_pair:
        e = pair_errors(gt_T, list(per_pair[name][pairs]), pairs)
        side[name] = {"rpe_frame_mm": e[0], "rpe_frame_deg": e[1], "pairs": e[2],
                      "ms_per_pair": rows[name].get("ms_per_pair", float("nan"))}
    for name, (rel, ms) in o3.items():
        e = pair_errors(gt_T, rel, pairs)
        side[name] = {"rpe_frame_mm": e[0], "rpe_frame_deg": e[1], "pairs": e[2], "ms_per_pair": ms}
    table(f"TUM fr1_rpy: same {len(pairs)} pairs (every {args.o3d_stride}th), ours vs Open3D", side,
          ["rpe_frame_mm", "rpe_frame_deg", "pairs", "ms_per_pair"])
    out["tum_vs_open3d"] = side


# ----------------------------------------------------------------------------- synthetic

def eval_synthetic(args, out: dict) -> None:
    try:
        from env3d_torch.data.synthetic import make_preset, render_sequence
    except Exception as ex:
        print("synthetic renderer unavailable:", ex)
        return
    rows = {}
    cases = [("standstill, structured-light noise", "standstill", {}),
             ("slow random walk (0.1 m/s, 0.1 rad/s), structured-light noise", "random_walk", {}),
             ("pan/tilt sweep, structured-light noise", "pan_tilt", {})]
    for title, kind, kw in cases:
        g = torch.Generator().manual_seed(1)
        scene = make_preset("kitchen", "near", seed=0, H=args.H, W=args.W)
        fr, gt = render_sequence(scene, kind, n=args.synthetic_n, sensor="structured_light", generator=g, H=args.H, W=args.W, **kw)
        gt_T = gt["T_wc"].numpy()
        for name, mk in [("no registration", None)] + list(METHODS.items()):
            if mk is None:
                est, ms = np.repeat(np.eye(4)[None], len(gt_T) - 1, 0), float("nan")
            else:
                est, ms = run_ours(fr, mk)
            s = summarize(gt_T, est, 30.0)
            s["ms_per_pair"] = ms
            rows[f"{title} / {name}"] = s
    table(f"synthetic kitchen ({args.H}x{args.W}), {args.synthetic_n} frames: absolute error at the end", rows,
          ["E_abs_end_t_mm", "E_abs_end_r_deg", "rpe_frame_mm", "rpe_frame_deg", "ate_mm", "ms_per_pair"])
    out["synthetic"] = rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--last", type=int, default=449)
    ap.add_argument("--o3d-stride", type=int, default=10)
    ap.add_argument("--synthetic-n", type=int, default=60)
    ap.add_argument("--H", type=int, default=480)
    ap.add_argument("--W", type=int, default=640)
    ap.add_argument("--skip-tum", action="store_true")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--out", default="eval_registration.json", help="file name under benchmarks/results/")
    args = ap.parse_args()
    out = {"args": vars(args), "note": "timings on a shared 2-core CPU (noisy, 2-4x pessimistic)"}
    if not args.skip_synthetic:
        eval_synthetic(args, out)
    if not args.skip_tum:
        eval_tum(args, out)
    p = ROOT / "benchmarks" / "results" / args.out
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=1))
    print(f"\nwrote {p}")


if __name__ == "__main__":
    main()
