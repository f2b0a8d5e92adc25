"""Point classification evaluation (SPEC 4.5, Table 6.5 analogue): PC and RSD with the Table 6.4 presets.

Scenes: the synthetic labelled presets (``env3d_torch.data.synthetic.make_preset``: kitchen, table,
office, cupboard; each ``near`` (<= 1.8 m) and ``far`` (<= 3 m)), rendered with per-pixel surface
classes (plane, edge, corner near creases, cylinder, sphere) and structured-light noise. Every scene is
classified with the preset of its range. Metrics (appendix A; ``env3d_torch.eval.classification``):
micro recall R_mic and macro R/P/F over the 5 classes, and over 3 classes (plane, edge = edge + corner,
other = cylinder + sphere). Pixels without a label or a prediction are left out (``--count-unassigned``
counts unpredicted labelled pixels as misses).

Prints a table and writes ``benchmarks/results/eval_classification.json``.

    .venv/bin/python scripts/eval_classification.py [--H 240 --W 320] [--noise 1.0] [--seeds 0]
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

from env3d_torch import SurfaceClass  # noqa: E402
from env3d_torch.eval.classification import classification_scores, confusion_matrix  # noqa: E402
from env3d_torch.features import classify_points  # noqa: E402

CLS5 = [SurfaceClass.PLANE, SurfaceClass.EDGE, SurfaceClass.CORNER, SurfaceClass.CYLINDER, SurfaceClass.SPHERE]


def remap5(x: torch.Tensor) -> torch.Tensor:
    out = torch.full_like(x, -1)
    for i, c in enumerate(CLS5):
        out[x == int(c)] = i
    return out


def to3(x5: torch.Tensor) -> torch.Tensor:
    """5-class ids -> plane 0, edge 1 (edge + corner), other 2 (cylinder + sphere)."""
    lut = torch.tensor([0, 1, 1, 2, 2])
    return torch.where(x5 >= 0, lut[x5.clamp_min(0)], -1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--H", type=int, default=240)
    ap.add_argument("--W", type=int, default=320)
    ap.add_argument("--noise", type=float, default=1.0, help="structured-light sigma scale (0 = exact depth)")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0])
    ap.add_argument("--count-unassigned", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "eval_classification.json"))
    A = ap.parse_args()
    from env3d_torch.data.synthetic import PRESETS, VIEWS, make_preset, render, structured_light_noise

    scenes = []
    conf = {m: {v: {"5": 0, "3": 0} for v in VIEWS} for m in ("pc", "rsd")}
    times = {"pc": [], "rsd": []}
    for seed in A.seeds:
        for name in PRESETS:
            for view in VIEWS:
                r = render(make_preset(name, view, seed=seed), H=A.H, W=A.W)
                g = torch.Generator().manual_seed(seed)
                depth = structured_light_noise(r.depth, g, sigma_scale=A.noise, normals=r.normals, points=r.points) if A.noise > 0 else r.depth
                fr = r.frames(depth=depth)
                gt5 = remap5(r.surface_class)
                gt5 = torch.where(fr.valid[:, 0], gt5, -1)
                row = {"scene": name, "view": view, "seed": seed}
                for m in ("pc", "rsd"):
                    t = time.perf_counter()
                    lab = classify_points(fr, method=m, preset=view)
                    times[m].append(time.perf_counter() - t)
                    p5 = remap5(lab)
                    C5 = confusion_matrix(gt5, p5, n_classes=5, count_unassigned=A.count_unassigned)
                    C3 = confusion_matrix(to3(gt5), to3(p5), n_classes=3, count_unassigned=A.count_unassigned)
                    conf[m][view]["5"] = conf[m][view]["5"] + C5
                    conf[m][view]["3"] = conf[m][view]["3"] + C3
                    s5, s3 = classification_scores(C5), classification_scores(C3)
                    row[m] = {"R_mic": s5["R_mic"], "R_mac": s5["R_mac"], "P_mac": s5["P_mac"], "F_mac": s5["F_mac"],
                              "R_mic_3c": s3["R_mic"]}
                scenes.append(row)
                print(f"{name:9s} {view:4s} seed {seed}: PC R_mic {row['pc']['R_mic']:.3f} (3c {row['pc']['R_mic_3c']:.3f}), "
                      f"RSD R_mic {row['rsd']['R_mic']:.3f} (3c {row['rsd']['R_mic_3c']:.3f})", flush=True)
    summary = {}
    print(f"\n{'method':6s} {'view':5s} {'R_mic':>6s} {'R_mac':>6s} {'P_mac':>6s} {'F_mac':>6s} | 3c {'R_mic':>6s} {'R_mac':>6s} {'F_mac':>6s}"
          "   (pooled confusion over the scenes)")
    for m in ("pc", "rsd"):
        for v in list(VIEWS) + ["all"]:
            C5 = conf[m][v]["5"] if v != "all" else sum(conf[m][w]["5"] for w in VIEWS)
            C3 = conf[m][v]["3"] if v != "all" else sum(conf[m][w]["3"] for w in VIEWS)
            s5, s3 = classification_scores(C5), classification_scores(C3)
            summary[f"{m}/{v}"] = {"R_mic": s5["R_mic"], "R_mac": s5["R_mac"], "P_mac": s5["P_mac"], "F_mac": s5["F_mac"],
                                   "R_mic_3c": s3["R_mic"], "R_mac_3c": s3["R_mac"], "F_mac_3c": s3["F_mac"],
                                   "confusion_5": np.asarray(C5).tolist(), "per_class_R": [float(x) for x in s5["R"]]}
            print(f"{m:6s} {v:5s} {s5['R_mic']:6.3f} {s5['R_mac']:6.3f} {s5['P_mac']:6.3f} {s5['F_mac']:6.3f} |    "
                  f"{s3['R_mic']:6.3f} {s3['R_mac']:6.3f} {s3['F_mac']:6.3f}")
    mean_scene = {m: float(np.mean([s[m]["R_mic"] for s in scenes])) for m in ("pc", "rsd")}
    mean_scene3 = {m: float(np.mean([s[m]["R_mic_3c"] for s in scenes])) for m in ("pc", "rsd")}
    print(f"\nmean over scenes R_mic: PC {mean_scene['pc']:.3f}, RSD {mean_scene['rsd']:.3f}; 3 classes: PC {mean_scene3['pc']:.3f}, "
          f"RSD {mean_scene3['rsd']:.3f}  (source, Table 6.5: PC 0.700 / 0.718, RSD 0.583 / 0.595)")
    print(f"time per frame ({A.H}x{A.W}): PC {np.median(times['pc']) * 1e3:.0f} ms, RSD {np.median(times['rsd']) * 1e3:.0f} ms")
    res = {"args": vars(A), "scenes": scenes, "summary": summary, "mean_scene_R_mic": mean_scene, "mean_scene_R_mic_3c": mean_scene3,
           "ms_per_frame": {m: float(np.median(t) * 1e3) for m, t in times.items()},
           "classes_5": [str(c) for c in CLS5], "classes_3": ["plane", "edge", "other"]}
    out = pathlib.Path(A.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
