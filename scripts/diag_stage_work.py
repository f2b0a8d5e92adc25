"""How much work the costly kernels of ``segment()`` get on Kinect frames, call by call.

For TUM fr1_rpy frames (640x480), wraps four internals during ``segment()`` and records per call:

* ``rings`` (:func:`env3d_torch.segmentation.rings._rings_kernel`, the reclamation's rings): the
  first ring's front (pixels), the label changes of all rings, the distinct pixels changed and the
  pixels whose label differs after the call from before it (net), and the call's wall ms;
* ``free_components`` (``rings._free_components_kernel``, the curved stage's components of the
  unlabelled pixels, once per pass): the valid pixels scanned, the components, the pixels of the
  components of at least ``s_min_plane`` pixels, wall ms;
* ``layer_decisions`` (``layers._decide``, one call per round of the layer split): eligible
  segments, their pixels, segments accepted, segments for which the parallel-planes candidate ran
  (the free two-plane split did not separate them; ``stats[:, 4] != 0``), wall ms;
* ``resplit_mosaic`` (``grg.plane_stage`` on the curved stage's re-split mosaic): the mosaic's
  size and valid pixels, the planes found, and the wall ms of its stages (cells, seeds, grow,
  merge, pixels).

Wall times are those of the wrapped calls inside a normal ``segment()`` call (one torch thread,
after one warm-up call per frame); use ``scripts/time_segmentation_tum.py`` for frame times.
Writes JSON (default ``benchmarks/results/diag_stage_work.json``).

    ENV3D_DATA=../shared/data .venv/bin/python scripts/diag_stage_work.py [--frames 0,15,30,45,200] [--out PATH]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import env3d_torch as m  # noqa: E402
from env3d_torch.segmentation import grg, layers, rings  # noqa: E402


def _ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1e3, 3)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", default="0,15,30,45,200")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "diag_stage_work.json"))
    A = ap.parse_args()
    if not rings.available():
        raise SystemExit("numba is not available: the kernels recorded here do not run")
    torch.set_num_threads(1)
    seq = m.TumSequence(m.data_root() / "tum_fr1_rpy")
    frames = [int(i) for i in A.frames.split(",")]
    rec: dict = {}

    o_rings, o_free, o_decide, o_stage = rings._rings_kernel, rings._free_components_kernel, layers._decide, grg.plane_stage

    def w_rings(L, cand, *a):
        L0 = L.copy()
        t0 = time.perf_counter()
        out = o_rings(L, cand, *a)
        dt = _ms(t0)
        n_ch, px = int(out[0]), out[1]
        rec["rings"].append(dict(front=int(cand.size), changes=n_ch, pixels_changed=int(np.unique(px).size),
                                 net=int((L0 != L).sum()), ms=dt))
        return out

    def w_free(pix, *a):
        t0 = time.perf_counter()
        out = o_free(pix, *a)
        dt = _ms(t0)
        rec["free_components"].append(dict(valid_scanned=int(pix.size), components=int(out[0]) - 1,
                                           big_pixels=int(out[3].size), ms=dt))
        return out

    def w_decide(L, P, sg, elig, *a):
        t0 = time.perf_counter()
        out = o_decide(L, P, sg, elig, *a)
        dt = _ms(t0)
        st, e, Ln = out[1].numpy(), elig.numpy(), L.numpy()
        rec["layer_decisions"].append(dict(eligible=int(e.sum()), pixels=int(((Ln >= 0) & e[np.clip(Ln, 0, None)]).sum()),
                                           accepted=int(st[:, 3].sum()), parallel_ran=int((st[:, 4] != 0).sum()), ms=dt))
        return out

    def w_stage(P, V, prm, c, noise=None, tick=None):
        if tick is not None:  # the frame's own plane stage
            return o_stage(P, V, prm, c, noise=noise, tick=tick)
        tm, t0 = {}, [time.perf_counter()]

        def tk(name):
            t1 = time.perf_counter()
            tm[name] = round(tm.get(name, 0.0) + (t1 - t0[0]) * 1e3, 3)
            t0[0] = t1
        out = o_stage(P, V, prm, c, noise=noise, tick=tk)
        rec["resplit_mosaic"].append(dict(shape=list(V.shape), valid=int(V.sum()), cell=int(c), planes=len(out[1]), stage_ms=tm,
                                          ms=round(sum(tm.values()), 3)))
        return out

    rows = {}
    for f in frames:
        fr = seq[f]
        m.segment(fr)  # warm-up (compiles on the first frame)
        rec = {k: [] for k in ("rings", "free_components", "layer_decisions", "resplit_mosaic")}
        rings._rings_kernel, rings._free_components_kernel, layers._decide, grg.plane_stage = w_rings, w_free, w_decide, w_stage
        try:
            res = m.segment(fr)[0]
        finally:
            rings._rings_kernel, rings._free_components_kernel, layers._decide, grg.plane_stage = o_rings, o_free, o_decide, o_stage
        rows[f"tum{f}"] = dict(segments=len(res.segments), **rec)
        print(f"tum{f}: {len(res.segments)} segments")
        for k, v in rec.items():
            for r in v:
                print(f"  {k:16s} " + ", ".join(f"{a}={b}" for a, b in r.items()))
    out = pathlib.Path(A.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(frames=frames, rows=rows), indent=1))
    print("wrote", out)


if __name__ == "__main__":
    main()
