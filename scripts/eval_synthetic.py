"""Evaluate the synthetic scenes and sensor models.

1. The 8 preset scenes (4 setups x near/far, like the source's labelled data set, Appendix B):
   max depth, instance counts, per-pixel class shares (plane / cylinder / sphere / edge / corner).
2. Structured-light model: measured depth-noise std on a fronto-parallel wall at 0.5-4 m against
   sigma = 1.425e-3 z^2 and against ``checks/common.py``'s ``kinect_noise`` (same model, NumPy).
3. ToF model on the kitchen/far scene: shares of flying / amplitude / wrapped noise and how well the
   SPEC's amplitude filter ``A < A_th`` (A_th = 0.03) separates injected amplitude noise.

Prints tables and writes ``benchmarks/results/eval_synthetic.json``.
Usage: .venv/bin/python scripts/eval_synthetic.py [--H 480 --W 640] [--seeds 2]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch import SurfaceClass  # noqa: E402
from env3d_torch.data.synthetic import (  # noqa: E402
    PRESETS, Plane, Scene, make_preset, render, structured_light_noise, tof_sensor,
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--H", type=int, default=240)
    ap.add_argument("--W", type=int, default=320)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "eval_synthetic.json"))
    A = ap.parse_args()
    H, W = A.H, A.W
    out: dict = {"H": H, "W": W, "presets": {}, "structured_light": [], "tof": {}}

    # ---- 1. presets
    cls_names = [c for c in SurfaceClass if c != SurfaceClass.OTHER]
    print(f"Preset scenes at {H}x{W}, seeds 0..{A.seeds - 1} (mean over seeds)")
    print(f"{'scene':16s} {'max z':>6s} {'inst':>5s} {'planes':>6s} {'cyl':>4s} {'sph':>4s} " +
          " ".join(f"{str(c):>8s}" for c in cls_names) + f" {'valid':>6s}")
    for name in PRESETS:
        for view in ("near", "far"):
            acc = []
            for seed in range(A.seeds):
                r = render(make_preset(name, view, seed, H=H, W=W))
                cls = r.surface_class[0]
                v = r.valid[0, 0]
                kinds = [e["cls"] for e in r.instances[0].values()]
                acc.append({"max_depth": float(r.depth.max()), "instances": len(kinds),
                            "planes": kinds.count(SurfaceClass.PLANE), "cylinders": kinds.count(SurfaceClass.CYLINDER),
                            "spheres": kinds.count(SurfaceClass.SPHERE),
                            "shares": {str(c): float((cls == int(c)).sum()) / max(1, int(v.sum())) for c in cls_names},
                            "valid": float(v.float().mean())})
            m = {k: float(np.mean([a[k] for a in acc])) for k in ("max_depth", "instances", "planes", "cylinders", "spheres", "valid")}
            m["max_depth"] = max(a["max_depth"] for a in acc)
            m["shares"] = {c: float(np.mean([a["shares"][c] for a in acc])) for c in acc[0]["shares"]}
            out["presets"][f"{name}/{view}"] = m
            print(f"{name + '/' + view:16s} {m['max_depth']:6.2f} {m['instances']:5.1f} {m['planes']:6.1f} {m['cylinders']:4.1f} "
                  f"{m['spheres']:4.1f} " + " ".join(f"{100 * m['shares'][str(c)]:7.1f}%" for c in cls_names) + f" {m['valid']:6.2f}")

    # ---- 2. structured light noise vs model and vs checks/common.py
    sys.path.insert(0, str(ROOT.parent / "shared" / "checks"))
    try:
        from common import kinect_noise  # type: ignore
    except Exception:  # noqa: BLE001
        kinect_noise = None
    print("\nStructured-light noise on a fronto-parallel wall (sigma model 1.425e-3 z^2)")
    print(f"{'z (m)':>6s} {'model mm':>9s} {'ours mm':>8s} {'checks mm':>10s} {'ours mean mm':>13s}")
    g = torch.Generator().manual_seed(0)
    for z in (0.5, 1.0, 2.0, 3.0, 4.0):
        r = render(Scene([Plane((0, 0, -1), z)], H=H, W=W))
        zn = structured_light_noise(r.depth, g)
        e = (zn - r.depth)[r.valid].double()
        row = {"z": z, "model_std": 1.425e-3 * z * z, "ours_std": float(e.std()), "ours_mean": float(e.mean())}
        if kinect_noise is not None:
            zc = kinect_noise(r.depth[0, 0].double().numpy(), np.random.default_rng(0))
            row["checks_std"] = float(np.std(zc - r.depth[0, 0].double().numpy()))
        out["structured_light"].append(row)
        print(f"{z:6.1f} {1e3 * row['model_std']:9.2f} {1e3 * row['ours_std']:8.2f} "
              f"{1e3 * row.get('checks_std', float('nan')):10.2f} {1e3 * row['ours_mean']:13.3f}")

    # ---- 3. ToF model
    r = render(make_preset("kitchen", "far", 0, H=H, W=W))
    d, a, m = tof_sensor(r, torch.Generator().manual_seed(0), low_amplitude=0.01)
    v = r.valid
    # classify the injected noise again from its causes
    d_nf, _, m_nf = tof_sensor(r, torch.Generator().manual_seed(0), flying=False, low_amplitude=0.01)
    amp_noise = v & (a < 0.01)
    fly = m & ~amp_noise
    A_th = 0.03
    removed = v & (a < A_th)
    tpr = float((removed & amp_noise).sum()) / max(1, int(amp_noise.sum()))
    fpr = float((removed & ~m).sum()) / max(1, int((v & ~m).sum()))
    gauss = (d - r.depth)[v & ~m].double()
    out["tof"] = {"noise_share": float(m[v].float().mean()), "flying_share": float(fly[v].float().mean()),
                  "amplitude_noise_share": float(amp_noise[v].float().mean()),
                  "amp_filter_A_th": A_th, "amp_filter_tpr": tpr, "amp_filter_fpr": fpr,
                  "gaussian_std_m": float(gauss.std()), "amplitude_range": [float(a[v].min()), float(a[v].max())]}
    t = out["tof"]
    print(f"\nToF on kitchen/far: injected noise {100 * t['noise_share']:.1f}% of valid pixels "
          f"(flying {100 * t['flying_share']:.1f}%, amplitude {100 * t['amplitude_noise_share']:.2f}%); "
          f"Gaussian part std {1e3 * t['gaussian_std_m']:.1f} mm; amplitude {t['amplitude_range'][0]:.3f}..{t['amplitude_range'][1]:.3f}")
    print(f"amplitude filter A < {A_th}: removes {100 * tpr:.1f}% of amplitude noise, {100 * fpr:.1f}% of good pixels")
    p = pathlib.Path(A.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=2))
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
