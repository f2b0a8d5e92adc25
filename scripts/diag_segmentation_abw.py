"""Per-region diagnosis of GRG on the ABW images (Hoover T=0.8).

For every GT region: its size, the best-overlap segment, both overlap fractions (of the GT region
and of the segment), and where the GT region's missing pixels are (unlabelled / in other segments /
in the best segment but outside). Prints a per-region table of the failures and a summary.

Usage: .venv/bin/python scripts/diag_segmentation_abw.py [--first 0] [--last 14] [--all] [--T 0.8]
"""
from __future__ import annotations

import argparse
import sys
import pathlib

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import env3d_torch  # noqa: E402
from env3d_torch import segment  # noqa: E402


def abw_frame(base: pathlib.Path, i: int):
    """ABW test image ``i``: ``(Frames, GT labels (H,W) int64)`` (the library's reader)."""
    from env3d_torch.data.readers import read_abw

    fr, G = read_abw(pathlib.Path(base) / f"abw.test.{i}.range")
    return fr, G[0].numpy()


def diagnose(G: np.ndarray, S: np.ndarray, T: float = 0.8):
    keep = G >= 10
    rows = []
    sids, s_cnt = np.unique(S[keep & (S >= 0)], return_counts=True)
    s_size = dict(zip(sids.tolist(), s_cnt.tolist()))
    for g in np.unique(G[keep]):
        m = G == g
        gs = int(m.sum())
        s = S[m]
        lab, cnt = np.unique(s[s >= 0], return_counts=True)
        if lab.size:
            j = int(np.argmax(cnt)); best, o = int(lab[j]), int(cnt[j])
        else:
            best, o = -1, 0
        unl = int((s < 0).sum())
        other = gs - unl - o
        of_g = o / gs
        of_s = o / s_size[best] if best >= 0 else 0.0
        # where the best segment spills: into which GT labels (edge band 1/2 do not count)
        spill = {}
        if best >= 0:
            gl, gc = np.unique(G[(S == best) & keep & ~m], return_counts=True)
            spill = {int(a): int(b) for a, b in zip(gl, gc)}
        ys, xs = np.nonzero(m)
        # the other segments holding pixels of this region: id -> (pixels here, their size, their majority GT)
        takers = {}
        for l, c in zip(lab.tolist(), cnt.tolist()):
            if l == best or c < 10:
                continue
            gl, gc = np.unique(G[(S == l) & keep], return_counts=True)
            takers[int(l)] = (int(c), int((S == l).sum()), int(gl[np.argmax(gc)]) if gl.size else -1)
        rows.append(dict(g=int(g), size=gs, best=best, of_g=of_g, of_s=of_s, unl=unl, other=other, takers=takers,
                         ok=bool(of_g >= T and of_s >= T), spill=spill, bbox=(int(ys.min()), int(xs.min()), int(ys.max()), int(xs.max()))))
    return rows


def cls_of(out, l):
    sg = [s for s in out.segments if s.id == l]
    return sg[0].cls.name if sg else "?"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=None)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--last", type=int, default=14)
    ap.add_argument("--T", type=float, default=0.8)
    ap.add_argument("--all", action="store_true", help="print correct regions too")
    A = ap.parse_args()
    base = pathlib.Path(A.data) if A.data else env3d_torch.data_root() / "abw"
    tot = dict(n=0, ok=0, unl=0, other=0, low_g=0, low_s=0)
    for i in range(A.first, A.last + 1):
        fr, G = abw_frame(base, i)
        out = segment(fr)[0]
        S = out.labels.cpu().numpy()
        for r in diagnose(G, S, A.T):
            tot["n"] += 1
            tot["ok"] += r["ok"]
            if not r["ok"]:
                tot["unl"] += r["unl"]; tot["other"] += r["other"]
                tot["low_g"] += r["of_g"] < A.T; tot["low_s"] += r["of_s"] < A.T
            if A.all or not r["ok"]:
                cls = ""
                if r["best"] >= 0:
                    sg = [s for s in out.segments if s.id == r["best"]]
                    cls = sg[0].cls.name if sg else "?"
                print(f"img {i:2d} g{r['g']:3d} n={r['size']:6d} best={r['best']:3d} {cls:8s} of_g={r['of_g']:.2f} of_s={r['of_s']:.2f} "
                      f"unl={r['unl']:5d} other={r['other']:5d} spill={r['spill']} bbox={r['bbox']}")
                if r["takers"]:
                    print("      taken by (px here, seg size, seg majority GT, class): " + ", ".join(
                        f"{l}: ({a}, {b}, g{c}, {cls_of(out, l)})" for l, (a, b, c) in r["takers"].items()))
    print(f"regions {tot['n']}, ok {tot['ok']}; failures: GT-side short {tot['low_g']}, segment-side short {tot['low_s']}; "
          f"missing px of failures: unlabelled {tot['unl']}, in other segments {tot['other']}")


if __name__ == "__main__":
    main()
