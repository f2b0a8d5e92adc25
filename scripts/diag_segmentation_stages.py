"""Stage-by-stage under-segmentation diagnosis of GRG on a synthetic preset (the eval script's frame).

After each stage of :func:`env3d_torch.segmentation.grg.grg_frames` it lists the segments that hold
pixels of two or more GT instances (>= ``--min-px`` each), so one sees *where* two faces are joined:
the block stage (``seeds``: connected interior blocks, ``grown``: after the parallel block growing,
``cell merge``: after :func:`.graph.merge_cell_regions`; block labels expanded to pixels), then
``plane stage`` (pixel borders), ``curved`` (components, re-split, RANSAC planes), ``fill``,
``reclaim`` (boundary reclamation with carving) and ``final merge`` (:func:`.graph.merge_segments`).
Instances: ``r.instance`` ids of the rendered scene (``diag_segmentation_synthetic.py`` prints the
GT regions with their instances). The stages are observed by wrapping the module functions; a
stage whose function is not found is skipped.

Usage: .venv/bin/python scripts/diag_segmentation_stages.py --scene "kitchen far" [--seed 0] [--watch 7,19,25] [--set KEY=VALUE]
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from _overrides import add_set_argument, parse_sets  # (scripts/, on the path as the running script's folder)
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import env3d_torch  # noqa: E402
from env3d_torch.segmentation import classify, graph, grg  # noqa: E402
from diag_segmentation_synthetic import frame  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="kitchen far")
    ap.add_argument("--watch", default="", help="comma-separated instance ids: only segments holding one of them")
    ap.add_argument("--min-px", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="the preset's layout and noise seed (as eval_segmentation.py --seeds)")
    add_set_argument(ap)
    A = ap.parse_args()
    ov = parse_sets(A.set)
    name, view = A.scene.split()
    r, fr = frame(name, view, A.seed)
    inst = r.instance[0].numpy()
    H, W = inst.shape
    watch = {int(x) for x in A.watch.split(",") if x.strip()}
    cell = grg.scaled_cell(int(ov.get("cell", 10)), H, W)

    def report(L: np.ndarray, title: str):
        if L.shape != inst.shape:  # a crop (the curved stage's re-split mosaic): not this frame
            return
        print(f"== {title}")
        for s in np.unique(L[L >= 0]):
            ids, cnt = np.unique(inst[L == s], return_counts=True)
            parts = [(int(ids[i]), int(cnt[i])) for i in np.argsort(-cnt) if cnt[i] >= A.min_px]
            if len(parts) > 1 and (not watch or any(p[0] in watch for p in parts)):
                print(f"  seg {int(s):3d}: " + ", ".join(f"inst {i}: {c} px" for i, c in parts))

    def cells(Lc: torch.Tensor, title: str):
        Lp = np.repeat(np.repeat(Lc.cpu().numpy(), cell, 0), cell, 1)[:H, :W]
        if Lp.shape == inst.shape:
            report(Lp, title)

    def wrap(mod, fname, fn):
        f = getattr(mod, fname, None)
        if f is None:
            print(f"(no {mod.__name__}.{fname}: stage skipped)")
            return

        def g(*a, **k):
            out = f(*a, **k)
            fn(out, a)
            return out

        setattr(mod, fname, g)

    def grow_hook(out, a):
        cells(a[0], "seeds (interior blocks)")
        cells(out, "grown (block growing)")

    wrap(grg, "_grow_cells", grow_hook)
    wrap(graph, "merge_cell_regions", lambda out, a: cells(out, "cell merge"))
    wrap(grg, "plane_stage", lambda out, a: report(out[0].cpu().numpy(), "plane stage (pixel borders)"))
    wrap(classify, "leftovers", lambda out, a: report(out.cpu().numpy(), "curved"))
    wrap(grg, "_fill", lambda out, a: report(out.cpu().numpy(), "fill"))
    wrap(grg, "_reclaim", lambda out, a: report(out.cpu().numpy(), "reclaim"))
    wrap(graph, "merge_segments", lambda out, a: report(torch.where(a[0] >= 0, out[a[0].clamp_min(0)], a[0]).cpu().numpy(),
                                                          "final merge"))
    env3d_torch.segment(fr, **ov)


if __name__ == "__main__":
    main()
