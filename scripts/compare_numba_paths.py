"""The compiled kernels against the tensor code (``ENV3D_NUMBA=0``, what other devices run), stage
by stage, on one frame of ``scripts/compare_segment_labels.py``: the labels after the plane stage
(the frame's and the re-split mosaic's), the curved stage, the fill, the reclamation, the cylinder
strips, the layer split and the final labels, each run in its own process. Prints per stage how
many pixels carry another label id, and for the final labels how many labelled pixels lie outside
their segment's best match in the other run (ids shift when a segment more or less is found) and
the segment counts.

    ENV3D_DATA=../shared/data .venv/bin/python scripts/compare_numba_paths.py [--frame pcl_office1]
"""
from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent

CHILD = r"""
import sys
import numpy as np, torch
sys.path.insert(0, {root!r}); sys.path.insert(0, {here!r})
import compare_segment_labels as csl
import env3d_torch
from env3d_torch.segmentation import classify, grg, layers
rec = {{}}
def wrap(mod, name, key, pick=lambda out: out):
    f0 = getattr(mod, name)
    def w(*a, **k):
        out = f0(*a, **k)
        n = sum(1 for q in rec if q.split("#")[0] == key)
        rec[f"{{key}}#{{n}}"] = pick(out).detach().cpu().numpy().copy()
        return out
    setattr(mod, name, w)
wrap(grg, "plane_stage", "plane stage", lambda o: o[0])
wrap(classify, "leftovers", "curved stage")
wrap(grg, "_fill", "fill")
wrap(grg, "_reclaim", "reclamation")
wrap(classify, "curved_plane_segments", "cylinder strips")
wrap(layers, "split_layers", "layer split")
fr = csl.frames()[{frame!r}]
rec["final#0"] = env3d_torch.segment(fr, compile=False)[0].labels.numpy()
np.savez({out!r}, **rec)
"""


def run(frame: str, out: str, numba: bool) -> None:
    env = dict(os.environ, ENV3D_NUMBA="1" if numba else "0")
    code = CHILD.format(root=str(HERE.parent), here=str(HERE), frame=frame, out=out)
    subprocess.run([sys.executable, "-c", code], env=env, check=True)


def best_match_outside(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    """Labelled pixels (in either) outside the best-matching segment of ``b`` for their ``a``
    segment, and the number of labelled pixels."""
    m = (a >= 0) | (b >= 0)
    pa, pb = a[m].astype(np.int64) + 1, b[m].astype(np.int64) + 1
    key = pa * (int(pb.max()) + 1) + pb
    uk, cnt = np.unique(key, return_counts=True)
    ka = uk // (int(pb.max()) + 1)
    best = {}
    for k, n in zip(ka.tolist(), cnt.tolist()):
        best[k] = max(best.get(k, 0), n)
    return int(m.sum()) - sum(best.values()), int(m.sum())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frame", default="pcl_office1")
    A = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        fa, fb = os.path.join(d, "numba.npz"), os.path.join(d, "tensor.npz")
        run(A.frame, fa, True)
        run(A.frame, fb, False)
        a, b = np.load(fa), np.load(fb)
        print(f"{A.frame}: labels of the compiled kernels against the tensor code (ENV3D_NUMBA=0)")
        for k in a.files:
            if k not in b.files:
                print(f"  {k:18s} only with numba")
                continue
            x, y = a[k], b[k]
            d_ = "other shape" if x.shape != y.shape else f"{int((x != y).sum())} px with another id"
            print(f"  {k:18s} {str(x.shape):12s} {d_}")
        x, y = a["final#0"].reshape(-1), b["final#0"].reshape(-1)
        out, n = best_match_outside(x, y)
        print(f"  final: {out} of {n} labelled px ({out / max(n, 1):.1%}) outside their segment's best match; "
              f"{len(np.unique(x[x >= 0]))} against {len(np.unique(y[y >= 0]))} segments")


if __name__ == "__main__":
    main()
