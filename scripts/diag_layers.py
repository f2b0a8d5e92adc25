"""The layer split's statistics on real and synthetic frames (env3d_torch/segmentation/layers.py).

For every plane segment the split examined: the separation ``D`` of its two sides in the smoothed
residual field and the step ``dl`` against the noise scale; prints the quantiles of ``D`` of the
segments that were not split (also of the parallel candidate's ``D`` where it was tried) and every
accepted split, per data set (ABW images 0-14, TUM fr1_rpy
frames, PCL's organized clouds with CAPE's and Open3D's sample frames, the synthetic presets with
structured-light noise). Writes JSON.

    python scripts/diag_layers.py [--out benchmarks/results/diag_layers.json]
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

import env3d_torch  # noqa: E402
from env3d_torch.segmentation import layers as ly  # noqa: E402

_LOG: list = []
_orig = ly.split_layers


def _hooked(*a, **k):
    lg: list = []
    k["log"] = lg
    out = _orig(*a, **k)
    _LOG.append(lg)
    return out


def _collect(frames_iter) -> dict:
    """Runs segment() on every frame; returns the statistics of all examined segments."""
    rows = []
    for name, fr in frames_iter:
        _LOG.clear()
        env3d_torch.segment(fr)
        for lg in _LOG:
            for p, st in enumerate(lg):
                for k in torch.nonzero(st[:, 0] > 0).squeeze(1).tolist():
                    D, dl, sc, acc, Dp = st[k].tolist()
                    rows.append({"frame": name, "round": p, "seg": k, "D": D, "dl_mm": dl * 1e3, "scale_mm": sc * 1e3,
                                 "split": bool(acc), "D_parallel": Dp})
    def quantiles(v: np.ndarray) -> dict:
        q = {f"q{int(x * 100)}": float(np.quantile(v, x)) for x in (0.5, 0.9, 0.99)} if v.size else {}
        return dict(q, max=float(v.max()) if v.size else None)

    un = [r for r in rows if not r["split"]]
    top = max(un, key=lambda r: r["D"]) if un else None
    Dp = np.array([r["D_parallel"] for r in un if r["D_parallel"] > 0])
    return {"examined": len(rows), "not_split_D": quantiles(np.array([r["D"] for r in un])),
            "parallel_tried_not_split": int(Dp.size), "parallel_not_split_D": quantiles(Dp),
            "max_not_split": top, "splits": [r for r in rows if r["split"]]}


def _abw():
    from env3d_torch.data.readers import read_abw

    root = env3d_torch.data_root() / "abw"
    for i in range(15):
        yield f"abw{i}", read_abw(root / f"abw.test.{i}.range")[0]


def _tum():
    from PIL import Image

    root = env3d_torch.data_root() / "tum_fr1_rpy"
    lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
    for i in range(0, min(len(lines), 450), 30):
        z = np.asarray(Image.open(root / lines[i][1]), np.float32) / 5000.0
        yield f"tum{i}", env3d_torch.Frames.from_depth(z[None], K[None])


def _other_real():
    """The other real frames of the data folder: PCL's organized Kinect clouds, CAPE's example, the
    first Open3D RGB-D frame."""
    from env3d_torch.data import readers

    root = env3d_torch.data_root()
    for f in sorted((root / "pcl_organized").glob("*.pcd")):
        yield f.name, readers.read_pcl_organized(f)
    if (root / "cape_example").is_dir():
        yield "cape_example 0", readers.read_cape(root / "cape_example", 0)
    if (root / "open3d_rgbd").is_dir():
        fr = readers.read_open3d_rgbd(root / "open3d_rgbd", max_frames=1)[0]
        yield "open3d_rgbd 0", fr


def _synthetic():
    from env3d_torch.data.synthetic import PRESETS, make_preset, render, structured_light_noise

    for name in PRESETS:
        for view in ("near", "far"):
            r = render(make_preset(name, view, seed=0), H=480, W=640)
            depth = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
            yield f"{name} {view}", r.frames(depth=depth)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "diag_layers.json"))
    a = ap.parse_args()
    ly.split_layers = _hooked
    out = {}
    root = env3d_torch.data_root()
    sets = [("synthetic", _synthetic)]
    if (root / "abw").is_dir():
        sets.insert(0, ("abw_0_14", _abw))
    if (root / "tum_fr1_rpy").is_dir():
        sets.insert(1, ("tum_fr1_rpy_every_30th", _tum))
    if (root / "pcl_organized").is_dir():
        sets.insert(-1, ("pcl_cape_open3d_frames", _other_real))
    print(f"{'data':24s} {'examined':>8s} {'D q50':>6s} {'q90':>6s} {'q99':>6s} {'max':>6s}  splits (frame: D, step mm / scale mm)")
    for name, gen in sets:
        s = _collect(gen())
        out[name] = s
        q = s["not_split_D"]
        sp = "; ".join(f"{r['frame']}: {r['D']:.1f}, {r['dl_mm']:.1f}/{r['scale_mm']:.1f}" for r in s["splits"])
        print(f"{name:24s} {s['examined']:8d} {q.get('q50', 0):6.2f} {q.get('q90', 0):6.2f} {q.get('q99', 0):6.2f} "
              f"{q['max'] or 0:6.2f}  {sp}")
        qp = s["parallel_not_split_D"]
        if s["parallel_tried_not_split"]:
            print(f"{'':24s} parallel candidate, tried and not split: {s['parallel_tried_not_split']}, D q50 {qp['q50']:.2f} "
                  f"q90 {qp['q90']:.2f} q99 {qp['q99']:.2f} max {qp['max']:.2f}")
        t = s["max_not_split"]
        if t:
            print(f"{'':24s} largest D not split: {t['frame']}: {t['D']:.2f}, step {t['dl_mm']:.1f} / scale {t['scale_mm']:.1f} mm")
    pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(a.out).write_text(json.dumps(out, indent=1))
    print("wrote", a.out)


if __name__ == "__main__":
    main()
