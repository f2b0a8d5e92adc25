"""Speed of the dataset readers and evaluation metrics, side by side with peers in the same run.

* TUM depth loading: ``TumSequence.frames`` (threaded PNG decode + one batched Frames) vs Open3D
  (``o3d.io.read_image`` per file + ``create_from_depth_image``-free float conversion) vs a plain
  single-threaded cv2 loop.
* Association: ``associate`` (sorted search) vs TUM's ``associate.py`` rule written literally.
* RPE: batched ``relative_pose_error`` vs the per-pair loop of ``checks/common.py``.
* Hoover: ``hoover_sweep`` (vectorised, overlap matrix once per image) vs ``checks/common.py``'s
  ``hoover_compare`` at each T, on all 15 ABW images with perturbed segmentations.
* PCL organized reading with the least-squares K fit, per file.

Median of repeated runs; prints a table and writes ``benchmarks/results/datasets.json``.
The CPU is shared with other jobs, so absolute times are noisy (often 2-4x pessimistic).
Usage: .venv/bin/python benchmarks/bench_datasets.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _timing import median_time  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch import data_root  # noqa: E402
from env3d_torch.data.tum import TumSequence, associate, read_file_list  # noqa: E402


def reference_associate(first: dict, second: dict, max_difference: float):
    fk, sk = list(first), list(second)
    cand = sorted((abs(a - b), a, b) for a in fk for b in sk if abs(a - b) < max_difference)
    out = []
    for _, a, b in cand:
        if a in fk and b in sk:
            fk.remove(a)
            sk.remove(b)
            out.append((a, b))
    return sorted(out)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--frames", type=int, default=32)
    A = ap.parse_args()
    n = A.repeats
    rows, res = [], {}
    data = data_root()
    checks = ROOT.parent / "shared" / "checks"
    common = None
    if (checks / "common.py").is_file():
        sys.path.insert(0, str(checks))
        import common  # noqa: F811

    tum = data / "tum_fr1_rpy"
    if (tum / "depth.txt").is_file():
        import cv2
        import open3d as o3d

        seq = TumSequence(tum)
        B = min(A.frames, len(seq))
        files = seq.depth_files[:B]
        t_ours = median_time(lambda: seq.frames(0, B), n)

        def o3d_load():
            return [np.asarray(o3d.io.read_image(str(f)), dtype=np.float32) / 5000.0 for f in files]

        def cv2_load():
            return [cv2.imread(str(f), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0 for f in files]

        t_o3d = median_time(o3d_load, n)
        t_cv2 = median_time(cv2_load, n)
        res["tum_load_ms_per_frame"] = dict(ours=t_ours / B * 1e3, open3d=t_o3d / B * 1e3, cv2_loop=t_cv2 / B * 1e3, frames=B)
        rows.append((f"TUM depth load ({B} frames 640x480)", "ms/frame", t_ours / B * 1e3, f"Open3D {t_o3d / B * 1e3:.2f}, cv2 loop {t_cv2 / B * 1e3:.2f}"))

        d = dict(read_file_list(tum / "depth.txt"))
        c = dict(read_file_list(tum / "groundtruth.txt"))
        da, ca = np.array(list(d)), np.array(list(c))
        t_a = median_time(lambda: associate(da, ca, 0.02), n)
        t_r = median_time(lambda: reference_associate(d, c, 0.02), 1, warm=0)
        i, j = associate(da, ca, 0.02)
        same = [(float(da[p]), float(ca[q])) for p, q in zip(i, j)] == reference_associate(d, c, 0.02)
        res["associate_ms"] = dict(ours=t_a * 1e3, reference=t_r * 1e3, pairs=int(len(i)), identical=bool(same),
                                   sizes=[len(d), len(c)])
        rows.append((f"associate depth x groundtruth ({len(d)}x{len(c)})", "ms", t_a * 1e3,
                     f"associate.py rule {t_r * 1e3:.0f} ms, identical={same}"))

        if common is not None:
            from env3d_torch.eval import relative_pose_error

            G = seq.gt_poses.numpy()
            rng = np.random.default_rng(0)
            est = np.linalg.inv(G[:-1]) @ G[1:]
            est[:, :3, 3] += rng.normal(0, 0.005, (len(est), 3))
            ts = seq.timestamps.numpy()
            t_ours = median_time(lambda: relative_pose_error(G, est, relative=True), n)
            t_ref = median_time(lambda: common.rpe(list(G), list(est), ts), n)
            r = relative_pose_error(G, est, relative=True)
            et, _, _ = common.rpe(list(G), list(est), ts)
            res["rpe_ms"] = dict(ours=t_ours * 1e3, checks_common=t_ref * 1e3, pairs=int(len(est)),
                                 max_abs_diff_m=float(np.abs(r.trans - et).max()))
            rows.append((f"RPE ({len(est)} pairs)", "ms", t_ours * 1e3, f"checks/common.rpe {t_ref * 1e3:.1f} ms"))

    abw = data / "abw"
    if (abw / "abw.test.0.gt-seg").is_file():
        from PIL import Image

        from env3d_torch.eval import hoover_compare, hoover_sweep

        rng = np.random.default_rng(1)
        G, S = [], []
        for k in range(15):
            g = np.array(Image.open(abw / f"abw.test.{k}.gt-seg")).astype(np.int64)
            s = g.copy()
            ids = np.unique(g[g >= 10])
            s[s == ids[1]] = ids[0]
            s[rng.random(s.shape) < 0.05] = -1
            s[200:260, 100:180] = 900
            G.append(g)
            S.append(s)
        Ts = np.round(np.linspace(0.51, 0.95, 10), 3)
        t_ours = median_time(lambda: hoover_sweep(G, S, Ts), n)
        agree = True
        if common is not None:
            def ref():
                return [[common.hoover_compare(g, s, T=float(t)) for g, s in zip(G, S)] for t in Ts]

            t_ref = median_time(ref, max(1, n // 2))
            R = ref()
            for a, t in enumerate(Ts):
                ours = hoover_compare(G, S, T=float(t))
                for key in ("correct", "over", "under", "missed", "noise"):
                    agree &= ours[key] == sum(r[key] for r in R[a])
        else:
            t_ref = float("nan")
        res["hoover_sweep_ms"] = dict(ours=t_ours * 1e3, checks_common=t_ref * 1e3, images=15, T_values=len(Ts),
                                      identical_counts=bool(agree))
        rows.append(("Hoover sweep (15 ABW images x 10 T)", "ms", t_ours * 1e3,
                     f"checks/common.hoover_compare {t_ref * 1e3:.0f} ms, identical={agree}"))

    pcl = data / "pcl_organized" / "milk_cartoon_all_small_clorox.pcd"
    if pcl.is_file():
        from env3d_torch.data.io import read_pcd_organized
        from env3d_torch.data.readers import read_pcl_organized

        t_ours = median_time(lambda: read_pcl_organized(pcl), n)
        t_o3d = median_time(lambda: read_pcd_organized(pcl), n)
        fr = read_pcl_organized(pcl)
        res["pcl_read_ms"] = dict(ours_with_K_fit=t_ours * 1e3, open3d_read_only=t_o3d * 1e3,
                                  fit_rms_px=float(fr.meta["fit_rms_px"][0]))
        rows.append(("PCL organized read + K fit (640x480)", "ms", t_ours * 1e3,
                     f"Open3D read alone {t_o3d * 1e3:.0f} ms; fit residual {fr.meta['fit_rms_px'][0]:.1e} px"))

    print(f"{'what':48s} {'unit':8s} {'ours':>9s}  peers (same run)")
    for w, u, v, p in rows:
        print(f"{w:48s} {u:8s} {v:9.2f}  {p}")
    out = ROOT / "benchmarks" / "results" / "datasets.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(results=res, repeats=n, note="shared 2-core CPU; timings noisy"), indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
