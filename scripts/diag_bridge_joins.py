"""The joins of the plane bridge (``segment(..., bridge_gap=...)``, :class:`env3d_torch.segmentation.connectivity.PlaneBridge`):
which pieces of one plane segment it keeps together, and how well their own planes agree.

For every group of joined pieces, every piece but the largest is compared with the largest one:

* ``n``: the pieces' pixel counts (small piece, large piece);
* ``angle``: the angle between their own least-squares plane normals (deg);
* ``about/own``: the small piece's RMS about the group's joint plane over its own fit's RMS (the
  coplanarity test of :func:`..connectivity._coplanar_pairs` bounds it by ``bridge_rms`` times the
  larger of its own and the joint fit's RMS);
* ``about/sig``: the same RMS over the frame's depth-noise bound ``sigma cos`` at the piece's
  centroid (the sensor's noise, from the frame's noise model);
* on the synthetic presets (structured-light noise, the seeds of ``eval_segmentation.py``): whether
  the join is right, i.e. both pieces mostly hold pixels of the same GT instance (one physical face).

On TUM fr1_rpy (no GT) every ``--step``-th frame. Prints one row per join and a summary (right /
wrong joins on the presets; on TUM the joins whose ``about/own`` or ``angle`` exceed the largest
value among the presets' right joins; per data set the joins that a bound on the sensor's noise,
``about <= 1.1 max(own RMS, sigma cos)``, would drop), and writes ``benchmarks/results/diag_bridge_joins.json``
(or ``--out``).

    ENV3D_DATA=../shared/data .venv/bin/python scripts/diag_bridge_joins.py [--seeds 0,1,2] [--step 40] [--set KEY=VALUE]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

import numpy as np
import torch

from _overrides import add_set_argument, parse_sets  # (scripts/, on the path as the running script's folder)

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import env3d_torch  # noqa: E402
from env3d_torch.segmentation import connectivity as _co  # noqa: E402
from env3d_torch.segmentation.grg import plane_from_moments  # noqa: E402

_JOINS: list = []  # filled by the wrapped _bridged_groups: one dict per joined small piece
_CC: dict = {}  # ... and the frame's component image (the pieces' ids), for the GT check
_orig = _co._bridged_groups


def _recording(L, cc, segs, pieces, boxes, moments, bridge):
    """:func:`connectivity._bridged_groups`, recording every joined piece against its group's largest."""
    grp = _orig(L, cc, segs, pieces, boxes, moments, bridge)
    _CC["cc"] = cc
    m0, m1, m2 = moments
    for g in np.unique(grp):
        mem = np.flatnonzero(grp == g)
        if mem.size < 2:
            continue
        big = mem[np.argmax(m0[mem])]
        N = np.concatenate([m0[mem], [m0[mem].sum()]])
        S1 = np.concatenate([m1[mem], m1[mem].sum(0, keepdims=True)])
        S2 = np.concatenate([m2[mem], m2[mem].sum(0, keepdims=True)])
        nrm, d, mu, lam = (t.numpy() for t in plane_from_moments(*(torch.from_numpy(np.ascontiguousarray(a)) for a in (N, S1, S2))))
        nj, dj = nrm[-1], d[-1]
        ib = int(np.flatnonzero(mem == big)[0])
        for t, p in enumerate(mem.tolist()):
            if p == big:
                continue
            about = float((nj @ m2[p] @ nj + 2.0 * dj * (nj @ m1[p])) / m0[p] + dj * dj)
            own = float(lam[t, 0])
            c = m1[p] / m0[p]
            cos = abs(float(nj @ c)) / max(float(np.linalg.norm(c)), 1e-12)
            y0, y1, x0, x1 = boxes[p]
            crop_c = cc[y0:y1 + 1, x0:x1 + 1] == pieces[p]
            ys, xs = np.nonzero(crop_c)
            sig = float(np.median(bridge.sigma[y0 + ys, x0 + xs]))
            _JOINS.append({"piece": int(pieces[p]), "big": int(pieces[big]), "n": int(m0[p]), "n_big": int(m0[big]),
                           "angle_deg": math.degrees(math.acos(min(1.0, abs(float(nrm[t] @ nrm[ib]))))),
                           "about_over_own": math.sqrt(max(about, 0.0)) / max(math.sqrt(max(own, 0.0)), 1e-4),
                           "about_over_sig": math.sqrt(max(about, 0.0)) / max(sig * max(cos, 0.2), 1e-6),
                           "depth_m": float(c[2])})
    return grp


def _gt_check(joins: list, inst: np.ndarray) -> None:
    """Mark each join right when both pieces' majority GT instance is the same."""
    cc = _CC["cc"]
    for j in joins:
        a = inst[cc == j["piece"]]
        b = inst[cc == j["big"]]
        ia = int(np.bincount(a[a >= 0]).argmax()) if (a >= 0).any() else -1
        ib = int(np.bincount(b[b >= 0]).argmax()) if (b >= 0).any() else -2
        j["right"] = ia == ib


def main() -> None:
    a = argparse.ArgumentParser()
    a.add_argument("--seeds", default="0,1,2")
    a.add_argument("--step", type=int, default=40, help="every N-th TUM frame")
    a.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "diag_bridge_joins.json"))
    add_set_argument(a)
    A = a.parse_args()
    kw = parse_sets(A.set)
    _co._bridged_groups = _recording
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise, PRESETS

    rows = {"synthetic": [], "abw": [], "tum": []}
    for name in PRESETS:
        for view in ("near", "far"):
            for seed in [int(s) for s in A.seeds.split(",") if s]:
                r = render(make_preset(name, view, seed=seed), H=480, W=640)
                depth = structured_light_noise(r.depth, torch.Generator().manual_seed(seed), normals=r.normals, points=r.points)
                _JOINS.clear()
                env3d_torch.segment(r.frames(depth=depth), **kw)
                if _JOINS:
                    _gt_check(_JOINS, r.instance[0].numpy())
                for j in _JOINS:
                    rows["synthetic"].append({"frame": f"{name} {view} s{seed}", **j})
    abw_root = env3d_torch.data_root() / "abw"
    if abw_root.exists():  # real range images with GT labels (10 and up: planar regions)
        sys.path.insert(0, str(ROOT / "scripts"))
        from eval_segmentation import abw_frame

        for i in range(15):
            fr, G = abw_frame(abw_root, i)
            _JOINS.clear()
            env3d_torch.segment(fr, **kw)
            if _JOINS:
                _gt_check(_JOINS, np.where(G >= 10, G, -1))
            for j in _JOINS:
                rows["abw"].append({"frame": f"abw{i}", **j})
    root = env3d_torch.data_root() / "tum_fr1_rpy"
    if root.exists():
        from PIL import Image

        lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
        K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
        for f in range(0, len(lines), A.step):
            z = np.asarray(Image.open(root / lines[f][1]), np.float32) / 5000.0
            _JOINS.clear()
            env3d_torch.segment(env3d_torch.Frames.from_depth(z[None], K[None]), **kw)
            for j in _JOINS:
                rows["tum"].append({"frame": f"tum{f}", **j})
    _co._bridged_groups = _orig

    cols = ("n", "n_big", "angle_deg", "about_over_own", "about_over_sig", "depth_m")
    print(f"{'frame':22s} {'n':>6s} {'n_big':>7s} {'angle':>6s} {'ab/own':>7s} {'ab/sig':>7s} {'z':>5s}  right")
    for part in ("synthetic", "abw", "tum"):
        for j in rows[part]:
            print(f"{j['frame']:22s} {j['n']:6d} {j['n_big']:7d} {j['angle_deg']:6.2f} {j['about_over_own']:7.2f} "
                  f"{j['about_over_sig']:7.2f} {j['depth_m']:5.2f}  {j.get('right', '')}")
    syn = rows["synthetic"]
    right = [j for j in syn if j["right"]]
    summary = {"synthetic_joins": len(syn), "synthetic_right": len(right), "abw_joins": len(rows["abw"]),
               "abw_right": sum(bool(j["right"]) for j in rows["abw"]), "tum_joins": len(rows["tum"])}
    if right:
        lim = {c: max(j[c] for j in right) for c in ("angle_deg", "about_over_own", "about_over_sig")}
        summary["right_max"] = lim
        summary["tum_beyond_right_max"] = {c: sum(j[c] > v for j in rows["tum"]) for c, v in lim.items()}
    # the joins that a per-piece bound on the sensor's noise instead of the joint fit's RMS would
    # drop: the piece's RMS about the joint plane above 1.1 times both its own RMS and sigma cos
    for part in ("synthetic", "abw", "tum"):
        summary[part + "_dropped_by_noise_bound"] = sum(j["about_over_own"] > 1.1 and j["about_over_sig"] > 1.1 for j in rows[part])
    for part in ("synthetic", "abw", "tum"):
        if rows[part]:
            summary[part + "_median"] = {c: float(np.median([j[c] for j in rows[part]])) for c in cols}
    print(json.dumps(summary, indent=1))
    out = pathlib.Path(A.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": "scripts/diag_bridge_joins.py " + " ".join(sys.argv[1:]), "overrides": kw,
                               "summary": summary, "joins": rows}, indent=1))
    print("wrote", out)


if __name__ == "__main__":
    main()
