"""In-process A/B timing of single segmentation stages: this checkout's code against another
checkout's (a ``git worktree`` of an older commit), on the inputs the stage receives in
``segment()`` on TUM fr1_rpy frames 0/15/30/45/200, the two versions interleaved call by call
(the machine's drift, which swamps whole-frame comparisons on the shared CPU, hits both alike).

Stages: ``describe`` (``describe.describe_frame`` with that checkout's ``contours.py``),
``connectivity`` (``connectivity.split_disconnected``). The other checkout's modules are loaded
into this package under new names, so both versions share everything else. Prints the median and
the minimum per frame of both and writes JSON.

    ENV3D_DATA=../shared/data .venv/bin/python scripts/ab_stage_timing.py --base /tmp/wt [--reps 12] [--out PATH]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _load(base: pathlib.Path, mod: str, alias: str):
    """``env3d_torch/segmentation/<mod>.py`` of the checkout ``base`` as ``env3d_torch.segmentation.<alias>``."""
    name = f"env3d_torch.segmentation.{alias}"
    spec = importlib.util.spec_from_file_location(name, base / "env3d_torch" / "segmentation" / f"{mod}.py")
    m = importlib.util.module_from_spec(spec)
    sys.modules[name] = m
    spec.loader.exec_module(m)
    return m


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True, help="root of the other checkout")
    ap.add_argument("--reps", type=int, default=12)
    ap.add_argument("--out", default=None)
    A = ap.parse_args()
    import env3d_torch
    from env3d_torch.segmentation import connectivity as cn_new, describe as de_new
    from profile_segmentation_tum import tum_frames

    base = pathlib.Path(A.base).resolve()
    ct_old = _load(base, "contours", "contours_ab_base")
    de_old = _load(base, "describe", "describe_ab_base")
    de_old.mask_polygons = ct_old.mask_polygons  # the base's describe with the base's contours
    cn_old = _load(base, "connectivity", "connectivity_ab_base")
    frames = tum_frames()
    if not frames:
        print(f"no TUM frames under {env3d_torch.data_root() / 'tum_fr1_rpy'}")
        return
    caps = {"describe": [], "connectivity": []}
    f_de, f_cn = de_new.describe_frame, cn_new.split_disconnected

    def cap_de(*a, **k):
        caps["describe"].append((a, k))
        return f_de(*a, **k)

    def cap_cn(*a, **k):
        caps["connectivity"].append((a, k))
        return f_cn(*a, **k)

    de_new.describe_frame, cn_new.split_disconnected = cap_de, cap_cn
    try:
        for f in frames:
            env3d_torch.segment(f)
    finally:
        de_new.describe_frame, cn_new.split_disconnected = f_de, f_cn
    pairs = {"describe": (de_old.describe_frame, f_de), "connectivity": (cn_old.split_disconnected, f_cn)}
    out = {}
    print(f"{'stage':14s} {'base med':>9s} {'now med':>9s} {'base min':>9s} {'now min':>9s}  ms per frame (TUM 0/15/30/45/200)")
    for stage, (old, new) in pairs.items():
        calls = caps[stage]
        for fn in (old, new):  # compile / warm up
            for a, k in calls:
                fn(*a, **k)
        t = {"base": np.zeros((A.reps, len(calls))), "now": np.zeros((A.reps, len(calls)))}
        for r in range(A.reps):
            for j, (a, k) in enumerate(calls):
                for tag, fn in ((("base", old), ("now", new)) if (r + j) % 2 == 0 else (("now", new), ("base", old))):
                    t0 = time.perf_counter()
                    fn(*a, **k)
                    t[tag][r, j] = (time.perf_counter() - t0) * 1e3
        row = {tag: {"median_ms_per_frame": float(np.median(v, 0).mean()), "min_ms_per_frame": float(v.min(0).mean())} for tag, v in t.items()}
        out[stage] = row
        print(f"{stage:14s} {row['base']['median_ms_per_frame']:9.2f} {row['now']['median_ms_per_frame']:9.2f} "
              f"{row['base']['min_ms_per_frame']:9.2f} {row['now']['min_ms_per_frame']:9.2f}")
    if A.out:
        import subprocess

        rev = lambda d: subprocess.run(["git", "-C", str(d), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()  # noqa: E731
        pathlib.Path(A.out).write_text(json.dumps({"base": rev(base) or str(base), "now": rev(ROOT), "reps": A.reps, "stages": out}, indent=1))
        print("wrote", A.out)


if __name__ == "__main__":
    main()
