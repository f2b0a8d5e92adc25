"""Preview image of the 8 preset scenes: colour | depth | instances | surface classes (grey plane, blue
cylinder, green sphere, red edge, yellow corner), near and far side by side.

Usage: .venv/bin/python scripts/show_synthetic.py [--seed 0] [--H 240 --W 320] [--out outputs/synthetic_presets.png]
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch.data.synthetic import PRESETS, make_preset, render  # noqa: E402

_CLS = np.array([[200, 200, 200], [0, 0, 255], [0, 255, 0], [255, 0, 0], [255, 255, 0], [255, 0, 255]], np.uint8)


def tiles(r, max_depth: float = 3.0) -> np.ndarray:
    col = (r.color[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    d = np.clip(r.depth[0, 0].numpy() / max_depth, 0, 1)
    dep = (np.stack([d] * 3, -1) * 255).astype(np.uint8)
    inst = r.instance[0].numpy()
    pal = np.random.default_rng(1).integers(40, 255, (256, 3)).astype(np.uint8)
    ins = np.where(inst[..., None] >= 0, pal[inst % 256], 0).astype(np.uint8)
    cls = r.surface_class[0].numpy()
    cl = np.where(cls[..., None] >= 0, _CLS[cls.clip(0)], 0).astype(np.uint8)
    return np.concatenate([col, dep, ins, cl], 1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--H", type=int, default=240)
    ap.add_argument("--W", type=int, default=320)
    ap.add_argument("--out", default=str(ROOT / "outputs" / "synthetic_presets.png"))
    A = ap.parse_args()
    import cv2

    rows = [np.concatenate([tiles(render(make_preset(n, v, A.seed, H=A.H, W=A.W))) for v in ("near", "far")], 1) for n in PRESETS]
    img = np.concatenate(rows, 0)
    out = pathlib.Path(A.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    print(f"wrote {out} ({img.shape[1]}x{img.shape[0]})")


if __name__ == "__main__":
    main()
