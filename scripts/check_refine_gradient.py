"""The `refine` project check's gradient scene, as rendered by the check and as it was meant.

The check (``../shared/checks/refine.py``) renders ``cylinder_scene(rng, H=120, W=160, ...)``:
that helper always uses the 640x480 camera (fx 525, cx 319.5, cy 239.5), so the 160x120 image
is the top-left crop of the 640x480 view, and the check then passes ``K / 4`` with it. This
script prints the ground-truth labels of that crop and what ``segment`` finds there; then it
renders the same scene at 640x480, subsamples it by 4 (which is what ``K / 4`` describes) and
runs the check's gradient test on it: a loss on the refined cylinder radii, backpropagated to
the depth. First it runs the check's other part as the check does: ten noisy 640x480 scenes with
one cylinder each, the mean radius error of ``segment`` (closed form) against
``refine_primitives`` (the check needs 30 % lower in at least 8 scenes).

Usage: .venv/bin/python scripts/check_refine_gradient.py [--checks ../shared/checks] [--seed-base 0]
Needs the project checks folder (for its scene generator); exits 0 with a message without it.
Writes benchmarks/results/check_refine_gradient.json.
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

from env3d_torch import Frames, refine_primitives, segment  # noqa: E402


def _gradient(z: np.ndarray, K: np.ndarray) -> dict:
    zt = torch.tensor(z[None], dtype=torch.float64, requires_grad=True)
    fr = Frames.from_depth(zt, torch.tensor(K[None], dtype=torch.float64))
    seg = segment(fr)
    ref = refine_primitives(fr, seg, iterations=10)
    classes = [str(s.cls) for s in seg[0].segments]
    cyl = [s for s in ref[0].segments if "cyl" in str(s.cls).lower()]
    out = {"segments": classes, "cylinders": len(cyl), "grad_norm": None}
    if cyl:
        loss = sum(torch.as_tensor(s.params["radius"]).sum() for s in cyl)
        loss.backward()
        g = zt.grad
        out["grad_norm"] = float(g.norm()) if g is not None else None
        out["grad_finite"] = bool(torch.isfinite(g).all()) if g is not None else False
        out["radius"] = [float(torch.as_tensor(s.params["radius"]).detach().reshape(-1)[0]) for s in cyl]
    return out


def _radius_error(res, lab: np.ndarray, cyls) -> list:
    """The check's radius errors (m): for every GT cylinder, the segment holding most of its pixels,
    when that segment is a cylinder."""
    errs = []
    labels = res.labels.detach().cpu().numpy()
    for k, (_, _, rad, _) in enumerate(cyls):
        ids, cnt = np.unique(labels[(lab == 2 + k) & (labels >= 0)], return_counts=True)
        if not len(ids):
            continue
        sg = next((s_ for s_ in res.segments if int(s_.id) == ids[cnt.argmax()]), None)
        if sg is None or "cyl" not in str(sg.cls).lower():
            continue
        errs.append(abs(float(torch.as_tensor(sg.params["radius"]).detach().reshape(-1)[0]) - rad))
    return errs


def radius_scenes(cylinder_scene, seed_base: int, n: int = 10) -> dict:
    """The check's noisy scenes: closed-form (``segment``) and refined radius errors (mm)."""
    before, after = [], []
    for seed in range(n):
        rng = np.random.default_rng(seed_base + seed)
        cyls = [(rng.uniform(-0.4, 0.4), rng.uniform(1.2, 1.8), rng.uniform(0.03, 0.08), 0.45)]
        z, K, lab, _ = cylinder_scene(rng, cyls=cyls, box=False, noise=1.5)
        fr = Frames.from_depth(z[None], K[None])
        seg = segment(fr)
        ref = refine_primitives(fr, seg, iterations=10)
        before += _radius_error(seg[0], lab, cyls)
        after += _radius_error(ref[0], lab, cyls)
    b, r = float(np.mean(before)) * 1e3, float(np.mean(after)) * 1e3
    return {"scenes": n, "refined_scenes": len(after), "closed_form_mm": b, "refined_mm": r, "gain": 1.0 - r / max(b, 1e-12)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checks", default=str(ROOT.parent / "shared" / "checks"))
    ap.add_argument("--seed-base", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "check_refine_gradient.json"))
    a = ap.parse_args()
    if not (pathlib.Path(a.checks) / "common.py").exists():
        print(f"no project checks at {a.checks}: nothing to do")
        return
    sys.path.insert(0, a.checks)
    from common import cylinder_scene  # the check's own scene generator

    radii = radius_scenes(cylinder_scene, a.seed_base)
    print(f"the check's {radii['scenes']} noisy scenes: cylinders refined in {radii['refined_scenes']}; mean radius error "
          f"closed-form {radii['closed_form_mm']:.2f} mm -> refined {radii['refined_mm']:.2f} mm ({radii['gain']:.0%} lower)")
    cyls = [(0.0, 1.2, 0.06, 0.45)]
    # 1) as the check renders it: a 160x120 crop of the 640x480 camera, passed with K / 4
    rng = np.random.default_rng(a.seed_base + 99)
    z, K, lab, _ = cylinder_scene(rng, H=120, W=160, cyls=cyls, box=False)
    K4 = K.copy()
    K4[:2] /= 4.0
    K4[2, 2] = 1.0
    as_check = {"gt_labels": {int(k): int(v) for k, v in zip(*np.unique(lab, return_counts=True))}}
    as_check.update(_gradient(z, K4))
    # 2) as K / 4 describes: the 640x480 render subsampled by 4
    rng = np.random.default_rng(a.seed_base + 99)
    z, K, lab, _ = cylinder_scene(rng, cyls=cyls, box=False)
    z, lab = z[::4, ::4].copy(), lab[::4, ::4]
    consistent = {"gt_labels": {int(k): int(v) for k, v in zip(*np.unique(lab, return_counts=True))}}
    consistent.update(_gradient(z, K4))
    for name, r in (("as the check renders it (160x120 crop, K/4)", as_check),
                    ("640x480 render subsampled by 4 (consistent with K/4)", consistent)):
        print(f"{name}:")
        print(f"  GT labels {r['gt_labels']} (0 floor, 1 wall, 2 cylinder)")
        print(f"  segment() classes {r['segments']}; cylinders {r['cylinders']}; depth grad norm {r['grad_norm']}")
    pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(a.out).write_text(json.dumps({"radius_scenes": radii, "as_check": as_check, "consistent": consistent}, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
