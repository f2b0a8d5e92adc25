"""What the optional GRG stages cost and give: wall time on real Kinect frames against accuracy.

For each variant (``segment()`` keyword overrides: the defaults, then one stage switched off at a
time, the planes-only mode) prints and stores

* the median wall ms per frame on TUM fr1_rpy frames 0/15/30/45/200 (640x480; the variants are
  interleaved in every round, each round starting one variant later, so the machine's drift hits
  them alike; ``--rounds``; the defaults run twice, which shows the spread of the timing itself);
* ABW 0-14 at T = 0.8 (correct regions, noise; ``eval_segmentation.abw``);
* the synthetic presets, seed 0 (near and far): GT regions correct at T = 0.8 and GT plane regions
  found (the visible-patch GT of ``eval_segmentation.py``).

Writes ``benchmarks/results/segmentation_switches.json``.

    .venv/bin/python scripts/switches_segmentation.py [--rounds 3] [--only defaults,layers=false]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import env3d_torch  # noqa: E402
import eval_segmentation as ev  # noqa: E402
from env3d_torch.data.synthetic import PRESETS, gt_segments  # noqa: E402
from env3d_torch.eval import hoover_compare  # noqa: E402
from diag_segmentation_synthetic import frame  # noqa: E402

VARIANTS = {
    "defaults": {},
    "layers=false": {"layers": False},
    "reclaim_refits=0": {"reclaim_refits": 0},
    "resplit=false": {"resplit": False},
    "hulls=false": {"hulls": False},
    "mode=planes": {"mode": "planes"},
    "mode=planes resplit=false": {"mode": "planes", "resplit": False},
    # every optional stage off (planes only, no re-split, reclamation, layer split or hull polygons)
    "planes, all optional stages off": {"mode": "planes", "resplit": False, "reclaim_iters": 0, "layers": False, "hulls": False},
    "defaults (again)": {},  # the spread of the timing itself
}


def synthetic_seed0(kw: dict) -> dict:
    """GT regions correct / GT plane regions found over the 8 presets' views (seed 0)."""
    tot = {"gt_regions": 0, "correct": 0, "gt_planes": 0, "planes_found": 0}
    for name in PRESETS:
        for view in ("near", "far"):
            r, fr = frame(name, view, 0)
            res = env3d_torch.segment(fr, **kw)[0]
            L = res.labels.numpy()
            reg, reg_of = ev.gt_regions(r, fr.valid[0, 0].numpy())
            c = hoover_compare(np.where(reg >= 0, reg + 10, 0), L, T=0.8)
            found, planes, _ = ev._planes_found(reg, reg_of, L, res, {g.id: g for g in gt_segments(r, 0)})
            tot["gt_regions"] += c["gt_regions"]
            tot["correct"] += c["correct"]
            tot["gt_planes"] += planes
            tot["planes_found"] += found
    return tot


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--only", default="", help="comma-separated variant names (default: all)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "segmentation_switches.json"))
    A = ap.parse_args()
    names = [n for n in VARIANTS if not A.only or n in A.only.split(",")]
    data = env3d_torch.data_root()
    root = data / "tum_fr1_rpy"
    frames = []
    if (root / "depth.txt").exists():
        from PIL import Image

        lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
        K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
        for i in (0, 15, 30, 45, 200):
            z = np.asarray(Image.open(root / lines[i][1]), np.float32) / 5000.0
            frames.append(env3d_torch.Frames.from_depth(z[None], K[None]))
    wall = {n: [[] for _ in frames] for n in names}
    for n in names:  # warm-up (compiles)
        for fr in frames[:1]:
            env3d_torch.segment(fr, **VARIANTS[n])
    for rnd in range(A.rounds):
        for n in names[rnd % len(names):] + names[:rnd % len(names)]:  # each round starts one variant later
            for j, fr in enumerate(frames):
                t = time.perf_counter()
                env3d_torch.segment(fr, **VARIANTS[n])
                wall[n][j].append((time.perf_counter() - t) * 1e3)
    rows = {}
    abw_root = data / "abw"
    for n in names:
        ev.OVERRIDES.clear()
        ev.OVERRIDES.update(VARIANTS[n])
        row = {"overrides": VARIANTS[n]}
        if frames:
            per = [float(np.median(w)) for w in wall[n]]
            row["tum_wall_ms_per_frame"] = per
            row["tum_wall_ms_mean"] = float(np.mean(per))
        if (abw_root / "abw.test.0.range").exists():
            a, t_med = ev.abw(abw_root)
            row["abw_T08"] = a["0.8"]
        row["synthetic_seed0"] = synthetic_seed0(VARIANTS[n])
        rows[n] = row
        s = row["synthetic_seed0"]
        tum = f"{row['tum_wall_ms_mean']:7.0f}" if "tum_wall_ms_mean" in row else "      -"
        ab = f"{row['abw_T08']['correct']:4d}/{row['abw_T08']['gt_regions']} noise {row['abw_T08']['noise']:3d}" if "abw_T08" in row else "-"
        print(f"{n:28s} TUM wall ms {tum}  ABW {ab}  synthetic correct {s['correct']}/{s['gt_regions']}  "
              f"planes {s['planes_found']}/{s['gt_planes']}", flush=True)
    ev.OVERRIDES.clear()
    out = pathlib.Path(A.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rounds": A.rounds, "tum_frames": [0, 15, 30, 45, 200], "variants": rows}, indent=1))
    print("wrote", out)


if __name__ == "__main__":
    main()
