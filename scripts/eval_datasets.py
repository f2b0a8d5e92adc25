"""Accuracy of the dataset readers and metrics on the real data (``data_root()``).

* TUM fr1_rpy: association identical to the associate.py rule; "no registration" RPE (identity
  motion, the checks' ``--still`` baseline: 3.01 mm, 1.893 deg per frame pair) and RPE per second.
* PCL organized: least-squares K and its reprojection residual for every file.
* ABW: plane-fit RMS of every GT region after the metric conversion (README: about 0.3-0.5 mm).
* Open3D RGB-D: ``odometry.log`` scored against ``trajectory.log`` (RPE, ATE, the source's e_rel/e_abs).
* Hoover: counts of a perfect and a degraded segmentation on all 15 ABW images, ours vs checks/common.py.

Prints a table and writes ``benchmarks/results/eval_datasets.json``.
Usage: .venv/bin/python scripts/eval_datasets.py
"""
from __future__ import annotations

import json
import math
import pathlib
import sys

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch import data_root, unproject  # noqa: E402
from env3d_torch.data import readers  # noqa: E402
from env3d_torch.data.tum import TumSequence, associate, read_file_list  # noqa: E402
from env3d_torch.eval import (  # noqa: E402
    absolute_trajectory_error, e_abs, e_rel, hoover_angle_error, hoover_compare, relative_pose_error,
)


def main() -> int:
    data = data_root()
    res: dict = {}
    rows: list[tuple[str, str]] = []
    checks = ROOT.parent / "shared" / "checks"
    common = None
    if (checks / "common.py").is_file():
        sys.path.insert(0, str(checks))
        import common  # noqa: F811

    tum = data / "tum_fr1_rpy"
    if (tum / "depth.txt").is_file():
        seq = TumSequence(tum)
        d = read_file_list(tum / "depth.txt")
        c = read_file_list(tum / "rgb.txt")
        i, j = associate([t for t, _ in d], [t for t, _ in c], 0.02)
        G = seq.gt_poses
        N = len(seq)
        ident = torch.eye(4, dtype=torch.float64).expand(N - 1, 4, 4)
        r = relative_pose_error(G, ident, relative=True)
        rs = relative_pose_error(G, G, timestamps=seq.timestamps, per_second=True)  # zero by construction
        still_ps = relative_pose_error(G, torch.eye(4, dtype=torch.float64).expand(N, 4, 4), timestamps=seq.timestamps,
                                       per_second=True)
        res["tum_fr1_rpy"] = dict(frames=N, depth_rgb_pairs=int(len(i)), gt_dt_max_s=float(seq.gt_dt.max()),
                                  still_rpe_mm=r.summary["trans_mean"] * 1e3, still_rpe_deg=r.summary["rot_deg_mean"],
                                  still_rpe_per_second_rmse_m=still_ps.summary["trans_rmse"],
                                  still_rpe_per_second_rmse_deg=still_ps.summary["rot_deg_rmse"],
                                  self_rpe_per_second=rs.summary["trans_max"])
        rows.append(("TUM fr1_rpy", f"{N} depth frames, {len(i)} depth-rgb pairs, GT |dt| <= {float(seq.gt_dt.max()) * 1e3:.1f} ms"))
        rows.append(("TUM fr1_rpy no-registration RPE", f"{r.summary['trans_mean'] * 1e3:.2f} mm, {r.summary['rot_deg_mean']:.3f} deg "
                     f"per pair (checks' constant: 3.01 mm, 1.893 deg)"))
        rows.append(("TUM fr1_rpy no-registration RPE/s", f"RMSE {still_ps.summary['trans_rmse'] * 1e3:.1f} mm, "
                     f"{still_ps.summary['rot_deg_rmse']:.2f} deg ({still_ps.summary['pairs']} pairs 1 s apart)"))

    pcl = data / "pcl_organized"
    if pcl.is_dir():
        out = {}
        for f in sorted(pcl.glob("*.pcd")):
            fr = readers.read_pcl_organized(f, with_color=False)
            K = fr.K[0]
            out[f.stem] = dict(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                               rms_px=fr.meta["fit_rms_px"][0], valid=float(fr.valid.float().mean()))
        res["pcl_fit"] = out
        worst = max(v["rms_px"] for v in out.values())
        rows.append(("PCL organized K fit", f"{len(out)} files, worst reprojection RMS {worst:.1e} px; "
                     + ", ".join(f"{k[:12]}: {v['fx']:.1f}/{v['cx']:.1f}" for k, v in out.items())))

    abw = data / "abw"
    if (abw / "abw.test.0.range").is_file():
        fr, lab = readers.read_abw(abw)
        P = unproject(fr).double()
        from scipy import ndimage

        res["abw_plane_rms_mm"] = {}
        for erode in (0, 3):
            rms_all = []
            for b in range(fr.B):
                L = lab[b].numpy()
                for rid in np.unique(L[L >= 10]).tolist():
                    m = L == rid
                    if erode:  # drop the region's border pixels (mixed / edge measurements)
                        m = ndimage.binary_erosion(m, iterations=erode)
                    m = torch.from_numpy(m) & fr.valid[b, 0]
                    if int(m.sum()) < 200:
                        continue
                    X = P[b][:, m].T
                    rms_all.append(float(torch.linalg.svdvals(X - X.mean(0))[-1] / math.sqrt(X.shape[0])))
            rms = np.array(rms_all) * 1e3
            res["abw_plane_rms_mm"][f"erode_{erode}px"] = dict(regions=int(len(rms)), median=float(np.median(rms)),
                                                             p90=float(np.percentile(rms, 90)), max=float(rms.max()))
            rows.append((f"ABW GT regions plane RMS (border -{erode} px)", f"{len(rms)} regions (>= 200 px): median "
                         f"{np.median(rms):.2f} mm, 90% {np.percentile(rms, 90):.2f} mm, max {rms.max():.2f} mm"))
        # Hoover on all 15 images: perfect and degraded segmentations, ours vs checks/common.py
        rng = np.random.default_rng(0)
        tot = {"perfect": {}, "degraded": {}}
        agree = True
        for b in range(fr.B):
            G = lab[b].numpy()
            S = G.copy()
            ids = np.unique(G[G >= 10])
            S[S == ids[1]] = ids[0]
            S[rng.random(S.shape) < 0.05] = -1
            S[200:260, 100:180] = 900
            ang = hoover_angle_error(P[b], G, S, T=0.8)
            tot.setdefault("degraded_angle", []).append((ang["mean_deg"], ang["pairs"]))
            for name, seg in (("perfect", G), ("degraded", S)):
                ours = hoover_compare(G, seg, T=0.8)
                for k in ("gt_regions", "correct", "over", "under", "missed", "noise"):
                    tot[name][k] = tot[name].get(k, 0) + ours[k]
                if common is not None:
                    ref = common.hoover_compare(G, seg, T=0.8)
                    agree &= all(ref[k] == ours[k] for k in ref)
        angs = tot.pop("degraded_angle")
        npairs = sum(p for _, p in angs)
        mean_ang = sum(a * p for a, p in angs) / max(npairs, 1)
        res["hoover_abw"] = dict(tot, degraded_angle_error_deg=mean_ang, degraded_angle_pairs=npairs,
                                 agrees_with_checks=bool(agree) if common is not None else None)
        rows.append(("Hoover ABW 0-14 T=0.8 (GT as seg)", f"{tot['perfect']['correct']}/{tot['perfect']['gt_regions']} correct"))
        rows.append(("Hoover ABW 0-14 T=0.8 (degraded)", ", ".join(f"{k} {v}" for k, v in tot["degraded"].items())
                     + f"; identical to checks/common.py: {agree if common is not None else 'n/a'}; "
                     f"angle error {mean_ang:.2f} deg over {npairs} adjacent correct pairs"))

    o3d_dir = data / "open3d_rgbd"
    if (o3d_dir / "odometry.log").is_file():
        fr, gt = readers.read_open3d_rgbd(o3d_dir, with_color=False)
        odo = fr.meta["odometry_T_wc"]
        r = relative_pose_error(gt, odo)
        a = absolute_trajectory_error(gt, odo)
        er = e_rel(gt, odo)
        ea = e_abs(gt, odo)
        res["open3d_odometry_vs_gt"] = dict(rpe_mm=r.summary["trans_mean"] * 1e3, rpe_deg=r.summary["rot_deg_mean"],
                                            ate_rmse_mm=a.rmse * 1e3, e_rel_t_mm=er["e_t_mean"] * 1e3, e_rel_r_mm=er["e_r_mean"] * 1e3,
                                            e_abs_t_mm=float(ea["e_t"]) * 1e3, e_abs_r_mm=float(ea["e_r"]) * 1e3)
        rows.append(("Open3D sample odometry.log vs trajectory.log",
                     f"RPE {r.summary['trans_mean'] * 1e3:.2f} mm {r.summary['rot_deg_mean']:.3f} deg/frame; ATE {a.rmse * 1e3:.2f} mm; "
                     f"e_rel t {er['e_t_mean'] * 1e3:.2f} mm r {er['e_r_mean'] * 1e3:.2f} mm; e_abs t {float(ea['e_t']) * 1e3:.2f} mm "
                     f"r {float(ea['e_r']) * 1e3:.2f} mm (d_bar = 2 m)"))

    for w, v in rows:
        print(f"{w:45s} {v}")
    out = ROOT / "benchmarks" / "results" / "eval_datasets.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
