"""How full the curved stage's re-split mosaic is, and what its empty area costs.

For TUM fr1_rpy frames, captures the mosaic that :func:`env3d_torch.segmentation.classify.leftovers`
hands to the plane stage at half the block size (the tiles of the components it re-splits), then
times :func:`env3d_torch.segmentation.grg.plane_stage` on it as it is and with as many empty rows
again appended (one thread, median of ``--reps``). The difference over the added pixels is the cost
of an empty mosaic pixel.

    ENV3D_DATA=../shared/data .venv/bin/python scripts/diag_resplit_mosaic.py [--frames 0,15,30,45,200] [--reps 9]
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import env3d_torch as m  # noqa: E402
from env3d_torch.segmentation import grg  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", default="0,15,30,45,200")
    ap.add_argument("--reps", type=int, default=9)
    A = ap.parse_args()
    torch.set_num_threads(1)
    seq = m.TumSequence(m.data_root() / "tum_fr1_rpy")
    orig, rec = grg.plane_stage, []

    def capture(P, V, prm, cell, noise=None, tick=None):
        if noise is None and tick is None:  # the mosaic's call (the frame's own call has a tick)
            rec.append((P.clone(), V.clone(), prm, cell))
        return orig(P, V, prm, cell, noise=noise, tick=tick)

    def med_ms(f):
        f()
        ts = []
        for _ in range(A.reps):
            t0 = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) * 1e3

    print(f"{'frame':7s} {'mosaic':>9s} {'fill':>5s} {'ms':>7s} {'ms, 2x rows':>12s} {'ns per empty px':>16s}")
    for i in (int(x) for x in A.frames.split(",")):
        rec.clear()
        grg.plane_stage = capture
        try:
            m.segment(seq[i])
        finally:
            grg.plane_stage = orig
        for P, V, prm, c in rec:
            H, W = V.shape
            P2 = torch.cat([P, P.new_zeros(3, H, W)], 1)
            V2 = torch.cat([V, V.new_zeros(H, W)], 0)
            a = med_ms(lambda: grg.plane_stage(P, V, prm, c))
            b = med_ms(lambda: grg.plane_stage(P2, V2, prm, c))
            print(f"tum{i:<4d} {H:4d}x{W:<4d} {float(V.float().mean()):5.2f} {a:7.2f} {b:12.2f} {(b - a) * 1e6 / (H * W):16.1f}")


if __name__ == "__main__":
    main()
