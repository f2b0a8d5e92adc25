"""Four cylinder tests on real and synthetic frames: the strip merge's span test
(``classify.merge_cylinder_strips``), the sagitta (``classify._bulges``, ``cyl_sagitta``), the
sphere alternative (``classify._sphere_fits_better``) and the circular-profile test of
``curved_plane_segments`` (``classify._profile_fits``).

* **Span**: for every group of planar strips that reaches the span test (a cylinder explained it and
  its residuals passed), the angle the group's points cover about the fitted axis
  (``primitives.cylinder.angular_coverage``, 2-98 %), the angle its strips' normals turn about it
  (``_strip_normals_span``) and whether the group is kept (normals <= arc + ``_STRIP_SPAN_TOL``).

* **Sagitta**: every cylinder hypothesis that reaches the test (the curved stage after its refit,
  the strip merge after the span test, ``curved_plane_segments``) is listed with its radius, the arc
  its points cover about the axis (2-98 %), the sagitta of that arc ``r (1 - cos(arc / 2))`` in
  noise bounds, and whether it is kept (sagitta >= ``cyl_sagitta`` noise bounds).
* **Sphere**: every hypothesis that reaches the sphere test, with the RMS of a sphere fit over that
  of the cylinder (rejected as a cylinder below ``curved_rms_ratio``).
* **Profile**: every hypothesis that reaches the profile test, with its ``_profile_chi2`` (the radial
  residuals' bin means along the arc; rejected above ``_PROFILE_CHI2``) and the share of its radial
  directions that face the camera by the plain rule (``cyl_convex``; this stage uses the
  noise-aware one).

On the synthetic presets (``--seeds``) each hypothesis is matched to the ground truth: the kind of
the instance that holds most of its points, and that share. TUM fr1_rpy: every ``--tum-step``-th
frame (when present).

    .venv/bin/python scripts/diag_cylinder_tests.py [--seeds 0,1,2] [--tum-step 30]

(was two scripts: ``diag_cylinder_strips.py``, the span test, is part of this one.)
"""
from __future__ import annotations

import argparse
import math
import pathlib
import sys

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import env3d_torch  # noqa: E402
import env3d_torch.primitives.cylinder as cylinder  # noqa: E402
from env3d_torch.data.synthetic import PRESETS, gt_segments  # noqa: E402
from env3d_torch.segmentation import classify  # noqa: E402
from diag_segmentation_synthetic import frame  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--tum-step", type=int, default=30)
    A = ap.parse_args()
    rows, sph, spans, prof, cur, pend = [], [], [], [], {}, {}
    orig, orig_s, orig_p = classify._bulges, classify._sphere_fits_better, classify._profile_fits
    arc0, nrm0 = cylinder.angular_coverage, classify._strip_normals_span

    def arc_hook(*a, **k):  # the span test calls it right after the normals' span (same group)
        v = arc0(*a, **k)
        n = pend.pop("n", None)
        if n is not None:
            spans.append((cur["label"], float(v), n))
        return v

    def nrm_hook(*a):
        pend["n"] = nrm0(*a)
        return pend["n"]

    def gt_of(pk) -> str:
        if cur.get("inst") is None:
            return ""
        K, inst, kinds = cur["K"], cur["inst"], cur["kinds"]  # the hypothesis' points projected -> GT instance
        p = pk.detach().numpy()
        u = np.rint(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(int).clip(0, inst.shape[1] - 1)
        v = np.rint(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(int).clip(0, inst.shape[0] - 1)
        ids, cnt = np.unique(inst[v, u], return_counts=True)
        return f"{kinds.get(int(ids[cnt.argmax()]), 'none')} {cnt.max() / cnt.sum():.2f}"

    def hook(pk, a, o, r, s_med, prm):
        kept = orig(pk, a, o, r, s_med, prm)
        arc = min(float(arc0(pk, a, o, trim=0.02)), math.pi)
        sag = float(r) * (1.0 - math.cos(arc / 2))
        rows.append((cur["label"], pk.shape[0], float(r), math.degrees(arc), sag / s_med, kept, gt_of(pk)))
        return kept

    def hook_s(pk, c_rms, prm):
        out = orig_s(pk, c_rms, prm)
        sph.append((cur["label"], pk.shape[0], float(classify.sphere_fit(pk)[2]) / max(c_rms, 1e-12), out is not None, gt_of(pk)))
        return out

    def hook_p(pk, a, o, r):
        out = orig_p(pk, a, o, r)
        q = pk - o
        w = q - (q @ a)[:, None] * a
        conv = float(((w * pk).sum(-1) < 0).double().mean())  # the plain convexity share (cyl_convex rule)
        prof.append((cur["label"], pk.shape[0], float(r), classify._profile_chi2(pk, a, o, r), out, gt_of(pk), conv))
        return out

    classify._bulges, classify._sphere_fits_better, classify._profile_fits = hook, hook_s, hook_p
    cylinder.angular_coverage, classify._strip_normals_span = arc_hook, nrm_hook
    n_syn = 0
    for seed in (int(s) for s in A.seeds.split(",") if s):
        for name in PRESETS:
            for view in ("near", "far"):
                r, fr = frame(name, view, seed)
                H, W = fr.depth.shape[-2:]
                cur.update(label=f"{name} {view} s{seed}", K=fr.K[0].double().numpy(), inst=r.instance[0].reshape(H, W).numpy(),
                           kinds={g.id: g.extra["kind"] for g in gt_segments(r, 0)})
                env3d_torch.segment(fr)
                n_syn += 1
    root = env3d_torch.data_root() / "tum_fr1_rpy"
    n_tum = 0
    if (root / "depth.txt").exists() and A.tum_step > 0:
        from PIL import Image

        lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
        K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
        for i in range(0, len(lines), A.tum_step):
            cur.update(label=f"tum {i}", inst=None)
            z = np.asarray(Image.open(root / lines[i][1]), np.float32) / 5000.0
            env3d_torch.segment(env3d_torch.Frames.from_depth(z[None], K[None]))
            n_tum += 1
    tol = math.degrees(classify._STRIP_SPAN_TOL)
    print(f"{'frame':22s} {'arc deg':>8s} {'normals deg':>11s}  kept (normals <= arc + {tol:.0f})")
    for label, a, n in spans:
        print(f"{label:22s} {math.degrees(a):8.1f} {math.degrees(n):11.1f}  {'yes' if n <= a + classify._STRIP_SPAN_TOL else 'no'}")
    print(f"{len(spans)} groups at the span test on {n_syn} synthetic and {n_tum} TUM frames\n")
    th = env3d_torch.segmentation.DEFAULTS["cyl_sagitta"]
    print(f"{'frame':22s} {'points':>6s} {'r m':>7s} {'arc deg':>7s} {'sagitta/noise':>13s}  kept (>= {th:g})  GT kind (share)")
    for label, n, r, arc, ratio, kept, gt in rows:
        print(f"{label:22s} {n:6d} {r:7.3f} {arc:7.1f} {ratio:13.2f}  {'yes' if kept else 'no ':3s}  {gt}")
    syn = [q for q in rows if q[6]]
    cyl = [q[4] for q in syn if q[6].startswith("cylinder")]
    print(f"{len(rows)} hypotheses ({len(syn)} synthetic, {len(rows) - len(syn)} on {n_tum} TUM frames); "
          f"synthetic cylinders: sagitta/noise {min(cyl, default=float('nan')):.2f}-{max(cyl, default=float('nan')):.2f}")
    rr = env3d_torch.segmentation.DEFAULTS["curved_rms_ratio"]
    print(f"\n{'frame':22s} {'points':>6s} {'sphere/cyl RMS':>14s}  sphere wins (< {rr:g})  GT kind (share)")
    for label, n, q, out, gt in sph:
        print(f"{label:22s} {n:6d} {q:14.2f}  {'yes' if out else 'no ':3s}  {gt}")
    for kind in ("cylinder", "sphere"):
        v = [q[2] for q in sph if q[4].startswith(kind)]
        print(f"synthetic {kind} hypotheses at the sphere test: {len(v)}, sphere/cylinder RMS "
              f"{min(v, default=float('nan')):.2f}-{max(v, default=float('nan')):.2f}")
    print(f"\n{'frame':22s} {'points':>6s} {'r m':>7s} {'plain convex':>12s} {'profile chi2':>12s}  circle (<= {classify._PROFILE_CHI2:g})  GT kind (share)")
    for label, n, r, c2, out, gt, conv in prof:
        print(f"{label:22s} {n:6d} {r:7.3f} {conv:12.3f} {c2:12.1f}  {'yes' if out else 'no ':3s}  {gt}")
    for kind in ("cylinder", "box_face", "sphere"):
        v = [q[3] for q in prof if q[5].startswith(kind)]
        print(f"synthetic {kind} hypotheses at the profile test: {len(v)}, chi2 "
              f"{min(v, default=float('nan')):.1f}-{max(v, default=float('nan')):.1f}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
