"""The strip merge's span test on real and synthetic frames (``classify.merge_cylinder_strips``).

For every group of planar strips that reaches the span test (a cylinder explained it and its
residuals passed), prints the frame, the angle the group's points cover about the fitted axis
(``primitives.cylinder.angular_coverage``, 2-98 %), the angle its strips' normals turn about it (``_strip_normals_span``) and whether
the group is kept as a cylinder (normals <= arc + ``_STRIP_SPAN_TOL``). Frames: the synthetic
presets (near and far, ``--seeds``) and every ``--tum-step``-th TUM fr1_rpy frame (when present).

    .venv/bin/python scripts/diag_cylinder_strips.py [--seeds 0,1,2] [--tum-step 30]
"""
from __future__ import annotations

import argparse
import math
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import env3d_torch  # noqa: E402
from env3d_torch.data.synthetic import PRESETS  # noqa: E402
import env3d_torch.primitives.cylinder as cylinder  # noqa: E402
from env3d_torch.segmentation import classify  # noqa: E402
from diag_segmentation_synthetic import frame  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--tum-step", type=int, default=30)
    A = ap.parse_args()
    rows, cur, pend = [], [""], {}
    arc0, nrm0 = cylinder.angular_coverage, classify._strip_normals_span

    def arc(*a, **k):  # called right after the normals' span (same group)
        v = arc0(*a, **k)
        rows.append((cur[0], float(v), pend.pop("n")))
        return v

    def nrm(*a):
        pend["n"] = nrm0(*a)
        return pend["n"]

    cylinder.angular_coverage, classify._strip_normals_span = arc, nrm
    frames = []
    for seed in (int(s) for s in A.seeds.split(",") if s):
        for name in PRESETS:
            for view in ("near", "far"):
                frames.append((f"{name} {view} s{seed}", seed, name, view))
    root = env3d_torch.data_root() / "tum_fr1_rpy"
    tum = []
    if (root / "depth.txt").exists() and A.tum_step > 0:
        lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
        tum = [(i, root / lines[i][1]) for i in range(0, len(lines), A.tum_step)]
    for label, seed, name, view in frames:
        cur[0] = label
        env3d_torch.segment(frame(name, view, seed)[1])
    if tum:
        from PIL import Image

        K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
        for i, png in tum:
            cur[0] = f"tum {i}"
            z = np.asarray(Image.open(png), np.float32) / 5000.0
            env3d_torch.segment(env3d_torch.Frames.from_depth(z[None], K[None]))
    tol = math.degrees(classify._STRIP_SPAN_TOL)
    print(f"{'frame':22s} {'arc deg':>8s} {'normals deg':>11s}  kept (normals <= arc + {tol:.0f})")
    for label, a, n in rows:
        print(f"{label:22s} {math.degrees(a):8.1f} {math.degrees(n):11.1f}  {'yes' if n <= a + classify._STRIP_SPAN_TOL else 'no'}")
    print(f"{len(rows)} groups tested on {len(frames)} synthetic and {len(tum)} TUM frames")


if __name__ == "__main__":
    main()
