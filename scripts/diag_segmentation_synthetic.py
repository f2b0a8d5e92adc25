"""Per-region diagnosis of GRG on the synthetic presets (Hoover T=0.8, the GT regions of
``scripts/eval_segmentation.py``: :func:`env3d_torch.data.synthetic.gt_regions`, ``--connect visible``
(default) or ``core``; ``--seed`` the presets' layout seed).

For every GT region: its instance, primitive kind, class, size, mean depth and incidence cosine, the
frame's noise bound ``sigma_eff`` at that depth (mm), the GT plane's ``d`` (m), the
best-overlap segment (class, RMS in mm), both overlap fractions, the unlabelled pixels, the GT regions the best
segment spills into and the other segments holding its pixels. Status: ``ok`` (correct at T),
``plane`` (found as a plane at 0.5 but not correct), ``under`` (the best segment holds most of the
region but also other regions), ``over`` (the region is cut into several segments), ``missed``.

Usage: .venv/bin/python scripts/diag_segmentation_synthetic.py [--scenes "kitchen far,cupboard far"] [--seed 0] [--connect visible] [--min-extent 2] [--all] [--detail] [--set KEY=VALUE]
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
from env3d_torch.data.synthetic import make_preset, render, structured_light_noise, gt_segments, PRESETS  # noqa: E402
from eval_segmentation import gt_regions  # noqa: E402


def frame(name: str, view: str, seed: int = 0, H: int = 480, W: int = 640):
    """The eval script's frame: rendered preset with structured-light noise (same seeds)."""
    r = render(make_preset(name, view, seed=seed), H=H, W=W)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(seed), normals=r.normals, points=r.points)
    return r, r.frames(depth=depth)


def diagnose(r, fr, res, T: float = 0.8, connect: str = "visible"):
    from env3d_torch.segmentation.cells import NoiseModel

    reg, reg_of = gt_regions(r, fr.valid[0, 0].numpy(), connect=connect)
    prm = res.meta["params"]
    noise = NoiseModel(*(torch.tensor(v, dtype=torch.float64) for v in res.meta["noise_bins"]), prm["sigma_a"], prm["sigma_0"])
    L = res.labels.numpy()
    gts = {g.id: g for g in gt_segments(r, 0)}
    lab = reg >= 0
    P = r.points[0].numpy()
    Nn = r.normals[0].numpy()
    seg_size = {int(a): int(b) for a, b in zip(*np.unique(L[lab & (L >= 0)], return_counts=True))}
    rows = []
    for g in sorted(reg_of):
        m = reg == g
        gs = int(m.sum())
        s = L[m]
        ids, cnt = np.unique(s[s >= 0], return_counts=True)
        best, o = (int(ids[cnt.argmax()]), int(cnt.max())) if ids.size else (-1, 0)
        of_g = o / gs
        of_s = o / seg_size[best] if best >= 0 else 0.0
        spill = {}
        if best >= 0:
            gl, gc = np.unique(reg[(L == best) & lab & ~m], return_counts=True)
            spill = {int(a): int(b) for a, b in zip(gl, gc) if b >= 10}
        takers = {int(a): int(b) for a, b in zip(ids, cnt) if a != best and b >= 10}
        inst = reg_of[g]
        gt = gts[inst]
        z = float(P[2][m].mean())
        p = P[:, m]
        cosi = float(np.abs((Nn[:, m] * p).sum(0) / np.linalg.norm(p, axis=0)).mean())
        ok = of_g >= T and of_s >= T
        cls = str(res.by_id(best).cls) if best >= 0 else "-"
        dn = None  # normal error (rad) of a GT plane found as a plane (overlap >= 0.5 both ways)
        if best >= 0 and int(gt.cls) == 0 and cls == "plane" and of_g >= 0.5 and of_s >= 0.5:
            n1 = res.by_id(best).params["normal"].double()
            dn = float(np.arccos(min(1.0, abs(float(n1 @ gt.params["normal"].double())))))
        if ok:
            st = "ok"
        elif of_g >= T:
            st = "under"
        elif of_g >= 0.5 and of_s >= 0.5:
            st = "half"
        elif best >= 0 and of_s < 0.5 and of_g >= 0.5:
            st = "under"
        elif best >= 0 and len(takers) >= 1 and of_g < T:
            st = "over" if of_s >= 0.5 else "under/over"
        else:
            st = "missed"
        sig = float(noise(torch.tensor([z], dtype=torch.float64))[0])  # the frame's sigma_eff at the region's depth
        seg_rms = res.by_id(best).extra.get("rms") if best >= 0 else None
        rows.append(dict(g=g, inst=inst, kind=gt.extra["kind"], cls=str(gt.cls), size=gs, n_inst=gt.n_pixels, z=z, cos=cosi,
                         sig_mm=sig * 1e3, gt_d=float(gt.params["d"]) if "d" in gt.params else None,
                         seg_rms_mm=None if seg_rms is None else float(seg_rms) * 1e3, best=best, seg_cls=cls, of_g=of_g, of_s=of_s, unl=int((s < 0).sum()), spill=spill, takers=takers,
                         status=st, dn=dn))
    return rows, reg, reg_of


def region_detail(res, reg: np.ndarray, g: int, gt, min_px: int = 10) -> list[str]:
    """Lines on GT region ``g``: every segment holding at least ``min_px`` of its pixels (its
    class, pixels in the region / in all, its plane's angle to the GT normal and ``d``, the RMS of its
    GRG model, which the 4-connected pieces of one split segment share), then the 4-neighbour
    pixel pairs between every two of them (0: the two do not touch)."""
    L = res.labels.numpy()
    m = reg == g
    ids, cnt = np.unique(L[m & (L >= 0)], return_counts=True)
    keep = [(int(a), int(b)) for a, b in zip(ids, cnt) if b >= min_px]
    out = []
    ng = gt.params["normal"].double().numpy() if "normal" in gt.params else None
    for k, c in keep:
        sg = res.by_id(k)
        rms = sg.extra.get("rms")
        txt = f"    seg {k:3d} {str(sg.cls)[:9]:>9s}: {c} of its {int((L == k).sum())} px"
        if "normal" in sg.params and ng is not None:
            ang = np.degrees(np.arccos(min(1.0, abs(float(sg.params["normal"].double().numpy() @ ng)))))
            txt += f", {ang:.2f} deg from the GT normal, d {float(sg.params['d']):.4f} m (GT {float(gt.params['d']):.4f})"
        if rms is not None:
            txt += f", model RMS {float(rms) * 1e3:.2f} mm"
        out.append(txt)
    from env3d_torch.segmentation.graph import segment_graph

    gr = segment_graph(res.labels.reshape(-1), *L.shape)  # the library's adjacency: pairs per touching segment pair
    pairs = {(int(e[0]), int(e[1])): int(c) for e, c in zip(gr["edges"], gr["count"])}
    for i in range(len(keep)):
        for j in range(i + 1, len(keep)):
            a, b = keep[i][0], keep[j][0]
            out.append(f"    seg {a} - seg {b}: {pairs.get((min(a, b), max(a, b)), 0)} 4-neighbour pixel pairs")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", default=",".join(f"{n} far" for n in PRESETS))
    ap.add_argument("--all", action="store_true", help="print correct regions too")
    ap.add_argument("--T", type=float, default=0.8)
    ap.add_argument("--seed", type=int, default=0, help="the presets' layout (and noise) seed, as eval_segmentation.py --seeds")
    ap.add_argument("--connect", default="visible", choices=("visible", "core"), help="the GT region definition (gt_regions)")
    ap.add_argument("--min-extent", type=int, default=2, help="GT regions: visible patches spanning this many rows and columns (eval_segmentation.py --min-extent)")
    ap.add_argument("--dn", type=float, default=0.05, help="also print correct regions with a normal error above this (rad)")
    add_set_argument(ap)
    ap.add_argument("--dump", default=None, help="folder for label / GT region images (.npy)")
    ap.add_argument("--detail", action="store_true", help="for every printed region that is not correct: the segments holding "
                    "its pixels (plane angle to the GT normal, d, RMS) and whether they touch")
    A = ap.parse_args()
    import eval_segmentation

    eval_segmentation.MIN_EXTENT[0] = A.min_extent
    ov = parse_sets(A.set)
    for sc in A.scenes.split(","):
        name, view = sc.strip().split()
        r, fr = frame(name, view, A.seed)
        res = env3d_torch.segment(fr, **ov)[0]
        rows, reg, reg_of = diagnose(r, fr, res, A.T, A.connect)
        gts = {gt.id: gt for gt in gt_segments(r, 0)}
        n_ok = sum(x["status"] == "ok" for x in rows)
        print(f"== {name} {view}: {n_ok}/{len(rows)} correct; segments {len(res.segments)}")
        print(f"{'g':>3s} {'inst':>4s} {'kind':>9s} {'cls':>9s} {'px':>6s} {'inst_px':>7s} {'z':>5s} {'cos':>5s} {'sig':>5s} {'gt_d':>6s} {'seg':>4s} {'segcls':>9s} {'rms':>5s} "
              f"{'of_g':>5s} {'of_s':>5s} {'unl':>5s} {'dn':>6s} status  spill(g:px) / takers(seg:px)")
        for x in rows:
            if x["status"] == "ok" and not A.all and not (x["dn"] or 0) > A.dn:
                continue
            f_ = lambda v, w, p: f"{'-':>{w}s}" if v is None else f"{v:{w}.{p}f}"  # noqa: E731
            print(f"{x['g']:3d} {x['inst']:4d} {x['kind']:>9s} {x['cls'][:9]:>9s} {x['size']:6d} {x['n_inst']:7d} {x['z']:5.2f} {x['cos']:5.2f} "
                  f"{x['sig_mm']:5.1f} {f_(x['gt_d'], 6, 3)} {x['best']:4d} {x['seg_cls'][:9]:>9s} {f_(x['seg_rms_mm'], 5, 1)} {x['of_g']:5.2f} {x['of_s']:5.2f} {x['unl']:5d} {'-' if x['dn'] is None else format(x['dn'], '.3f'):>6s} {x['status']:7s} "
                  f"{x['spill']} / {x['takers']}")
            if A.detail and x["status"] != "ok":
                print("\n".join(region_detail(res, reg, x["g"], gts[x["inst"]])))
        if A.dump:
            d = pathlib.Path(A.dump)
            d.mkdir(parents=True, exist_ok=True)
            np.save(d / f"{name}_{view}_labels.npy", res.labels.numpy())
            np.save(d / f"{name}_{view}_reg.npy", reg)
            np.save(d / f"{name}_{view}_inst.npy", r.instance[0].numpy())
            np.save(d / f"{name}_{view}_depth.npy", fr.depth[0, 0].numpy())


if __name__ == "__main__":
    main()
