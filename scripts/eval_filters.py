"""Filter accuracy: true/false positive rates over parameter sweeps (source Fig. 6.6, 6.9 analogues).

Two synthetic scenes with exactly known noise:

* **wall + speckles** (Fig. 6.9): a slightly tilted wall at ~2.5 m (640x480, Kinect intrinsics) with
  5 mm range jitter on every pixel (signal, not noise) and injected speckles: blobs of 1-36 pixels
  displaced along their rays by a per-blob offset ``+-U(0.1, 1.0)`` m plus per-pixel Gaussian noise
  ``sigma = 0.05`` m. Speckle filter (``d_th`` sweep) vs the ordered statistical outlier filter
  (eq. 4.19 ``d_th`` sweep for k = 4/8/24, and the mean + std rule) vs Open3D
  ``remove_statistical_outlier`` (``nb_neighbors`` x ``std_ratio``).
* **ToF room** (Fig. 6.6): wall, floor, a box and a dark checkerboard rendered analytically
  (``env3d_torch.data.scene``) and passed through ``env3d_torch.data.sensors.tof_sensor``
  (flying pixels, amplitude noise, phase wrap; ``noise_mask`` is the ground truth), 204x204.
  Amplitude filter (``a_th`` sweep), jump-edge filter (``xi_th`` sweep) and the cascade.

TP rate = removed noise / all noise pixels; FP rate = removed good pixels / all good pixels.

Usage: ``.venv/bin/python scripts/eval_filters.py [--seed 0] [--frames 3]``; prints tables and writes
``benchmarks/results/eval_filters.json``.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch.filters import (  # noqa: E402
    amplitude_filter,
    filter_depth,
    jump_edge_filter,
    speckle_filter,
    statistical_outlier_filter,
)
from env3d_torch.frames import Frames  # noqa: E402


def kinect_K(H: int, W: int, dtype=torch.float32) -> torch.Tensor:
    f = 525.0 * W / 640.0
    return torch.tensor([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1]], dtype=dtype)


def wall_speckle_scene(H: int = 480, W: int = 640, seed: int = 0, noise_frac: float = 0.03,
                       sigma: float = 0.05, jitter: float = 0.005):
    """-> depth (1,1,H,W), K (1,3,3), noise mask (1,1,H,W) bool (the injected speckle pixels)."""
    g = torch.Generator().manual_seed(seed)
    K = kinect_K(H, W)[None]
    u = torch.arange(W, dtype=torch.float32)
    x = ((u - K[0, 0, 2]) / K[0, 0, 0]).expand(H, W)
    z = 2.5 / (1 - 0.3 * x)  # plane z = 2.5 + 0.3 X (tilted ~17 deg)
    z = z * (1 + jitter / 2.5 * torch.randn(H, W, generator=g))
    noise = torch.zeros(H, W, dtype=torch.bool)
    offs = torch.zeros(H, W)
    target = noise_frac * H * W
    while noise.sum() < target:
        h, w = (int(v) for v in torch.randint(1, 7, (2,), generator=g))
        if float(torch.rand((), generator=g)) < 0.4:
            h = w = 1  # many isolated pixels
        y0 = int(torch.randint(0, H - h + 1, (), generator=g))
        x0 = int(torch.randint(0, W - w + 1, (), generator=g))
        if noise[max(0, y0 - 1):y0 + h + 1, max(0, x0 - 1):x0 + w + 1].any():
            continue  # keep blobs apart so that their sizes stay as drawn
        delta = float(torch.empty(()).uniform_(0.1, 1.0, generator=g)) * (1 if float(torch.rand((), generator=g)) < 0.5 else -1)
        noise[y0:y0 + h, x0:x0 + w] = True
        offs[y0:y0 + h, x0:x0 + w] = delta
    offs = offs + sigma * torch.randn(H, W, generator=g)
    z = torch.where(noise, (z + offs).clamp_min(0.3), z)
    return z[None, None], K, noise[None, None]


def tof_room(H: int = 204, W: int = 204, frames: int = 3, seed: int = 0, sigma: float = 0.004,
             low_amplitude: float = 0.01):
    """-> Frames (B = frames noise draws of one view) with amplitude, the noise mask and the
    amplitude-noise mask (the sensor model's ``A < low_amplitude`` pixels)."""
    from env3d_torch.data.scene import Box, Plane, Rect, Scene, render
    from env3d_torch.data.sensors import tof_sensor

    prims = [
        Plane((0, 0, 1), -3.2, reflectivity=0.6),  # back wall z = 3.2
        Plane((0, 1, 0), -0.9, reflectivity=0.4),  # floor y = 0.9 (below the camera)
        Box((0.35, 0.45, 1.6), (0.5, 0.9, 0.5), reflectivity=0.8),
    ]
    sq = 0.16
    for i in range(5):  # dark checkerboard squares on the wall
        for j in range(4):
            if (i + j) % 2 == 0:
                prims.append(Rect((-1.1 + i * sq, -0.6 + j * sq, 3.19), (0, 0, -1), (1, 0, 0), (sq, sq),
                                  reflectivity=0.04))
    f = 280.0 * W / 204.0  # PMD CamCube-like: 204x204 px, ~40 deg field of view
    K = torch.tensor([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1]])
    scene = Scene(prims, K=K, H=H, W=W)
    r = render(scene)
    g = torch.Generator().manual_seed(seed)
    ds, amps, masks = [], [], []
    for _ in range(frames):
        d, a, m = tof_sensor(r, generator=g, sigma=sigma, low_amplitude=low_amplitude)
        ds.append(d), amps.append(a), masks.append(m)
    d, a, m = torch.cat(ds), torch.cat(amps), torch.cat(masks)
    fr = Frames.from_depth(d, r.K.expand(frames, 3, 3).to(d.dtype), amplitude=a)
    return fr, m & fr.valid, fr.valid & (a < low_amplitude)


def rates(removed: torch.Tensor, noise: torch.Tensor, valid: torch.Tensor, **subsets: torch.Tensor) -> dict:
    """TP rate over all noise (and over each named noise subset), FP rate over good pixels."""
    good = valid & ~noise
    tp = float((removed & noise).sum()) / max(1, int(noise.sum()))
    fp = float((removed & good).sum()) / max(1, int(good.sum()))
    out = {"tp": round(tp, 4), "fp": round(fp, 4)}
    for name, sub in subsets.items():
        out[f"tp_{name}"] = round(float((removed & sub).sum()) / max(1, int(sub.sum())), 4)
    return out


def o3d_sor(depth: torch.Tensor, K: torch.Tensor, nb: int, ratio: float) -> tuple[torch.Tensor, float]:
    import open3d as o3d

    from env3d_torch.camera import unproject_depth

    P = unproject_depth(depth, K)[0].permute(1, 2, 0).reshape(-1, 3)
    v = (depth[0, 0] > 0).reshape(-1)
    idx = torch.nonzero(v).squeeze(1)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[idx].double().numpy()))
    t = time.perf_counter()
    _, keep = pc.remove_statistical_outlier(nb_neighbors=nb, std_ratio=ratio)
    dt = time.perf_counter() - t
    removed = torch.zeros(v.numel(), dtype=torch.bool)
    removed[idx] = True
    removed[idx[torch.as_tensor(np.asarray(keep, dtype=np.int64))]] = False
    return removed.view_as(depth), dt


def table(title: str, rows: list[dict], cols: list[str]) -> None:
    print(f"\n{title}")
    print("  ".join(f"{c:>12}" for c in cols))
    for r in rows:
        print("  ".join(f"{r[c]:>12.4g}" if isinstance(r[c], float) else f"{str(r[c]):>12}" for c in cols))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=3, help="noise draws of the ToF view")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "eval_filters.json"))
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # the times printed here are indicative only (see bench_filters.py)
    out: dict = {"setup": __doc__.split("Usage")[0].strip()}

    # ---------------------------------------------------------------- wall + speckles (Fig. 6.9)
    d, K, noise = wall_speckle_scene(seed=args.seed)
    valid = d > 0
    print(f"wall+speckle scene 640x480: {int(valid.sum())} points, {int(noise.sum())} noise ({noise.float().mean():.1%})")
    d_ths = [0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.75, 1.0]
    speckle_filter(d, K), statistical_outlier_filter(d, K)  # warm-up (imports, ray-geometry cache)
    rows = []
    for dth in d_ths:
        t = time.perf_counter()
        rm = speckle_filter(d, K, d_th=dth, s_min=50)[1]
        rows.append({"method": "speckle", "param": f"d_th={dth}", "d_th": dth, "time_ms": 1e3 * (time.perf_counter() - t),
                     **rates(rm, noise, valid)})
    for k in (4, 8, 24):
        for dth in d_ths:
            t = time.perf_counter()
            rm = statistical_outlier_filter(d, K, k=k, d_th=dth)[1]
            rows.append({"method": f"sor_k{k}", "param": f"d_th={dth}", "d_th": dth,
                         "time_ms": 1e3 * (time.perf_counter() - t), **rates(rm, noise, valid)})
    for ratio in (0.5, 1.0, 2.0, 3.0):
        t = time.perf_counter()
        rm = statistical_outlier_filter(d, K, k=8, std_ratio=ratio)[1]
        rows.append({"method": "sor_k8_std", "param": f"std_ratio={ratio}", "d_th": float("nan"),
                     "time_ms": 1e3 * (time.perf_counter() - t), **rates(rm, noise, valid)})
    for nb in (8, 20):
        for ratio in (0.5, 1.0, 2.0, 3.0):
            rm, dt = o3d_sor(d, K, nb, ratio)
            rows.append({"method": f"open3d_sor_nb{nb}", "param": f"std_ratio={ratio}", "d_th": float("nan"),
                         "time_ms": 1e3 * dt, **rates(rm, noise, valid)})
    table("wall + speckles (640x480): TP/FP rates (single-run times, shared CPU)", rows,
          ["method", "param", "tp", "fp", "time_ms"])
    # best operating points: max TP - FP
    best = {}
    for r in rows:
        m = r["method"]
        if m not in best or r["tp"] - r["fp"] > best[m]["tp"] - best[m]["fp"]:
            best[m] = r
    table("best operating point per method (max TP - FP)", list(best.values()), ["method", "param", "tp", "fp", "time_ms"])
    out["wall_speckle"] = {"n_points": int(valid.sum()), "n_noise": int(noise.sum()), "rows": rows, "best": best}

    # ---------------------------------------------------------------- ToF room (Fig. 6.6)
    fr, tnoise, amp_noise = tof_room(frames=args.frames, seed=args.seed)
    tvalid = fr.valid
    sub = {"amp": amp_noise, "fly": tnoise & ~amp_noise}  # amplitude noise / flying + wrapped pixels
    print(f"\nToF room 204x204 x {fr.B} draws: {int(tvalid.sum())} points, {int(tnoise.sum())} noise "
          f"({tnoise[tvalid].float().mean():.1%}; {int(amp_noise.sum())} amplitude noise)")
    trows = []
    for a_th in (0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.1):
        rm = amplitude_filter(fr.depth, fr.amplitude, a_th=a_th)[1]
        trows.append({"filter": "amplitude", "param": f"a_th={a_th}", **rates(rm, tnoise, tvalid, **sub)})
    for deg in (120, 150, 160, 165, 170, 175, 178):
        rm = jump_edge_filter(fr.depth, fr.K, xi_th=math.radians(deg))[1]
        trows.append({"filter": "jump_edge", "param": f"xi_th={deg}deg", **rates(rm, tnoise, tvalid, **sub)})
    for dth in (0.05, 0.1, 0.2, 0.3):
        rm = speckle_filter(fr.depth, fr.K, d_th=dth)[1]
        trows.append({"filter": "speckle", "param": f"d_th={dth}", **rates(rm, tnoise, tvalid, **sub)})
    for label, kw in (("tof cascade", {}), ("cascade a_th=0.01", {"amplitude": {"a_th": 0.01}}),
                      ("cascade a_th=0.01 xi_th=175", {"amplitude": {"a_th": 0.01}, "jump_edge": {"xi_th": math.radians(175)}})):
        t = time.perf_counter()
        _, rm = filter_depth(fr, "tof", **kw)
        ms = 1e3 * (time.perf_counter() - t) / fr.B
        trows.append({"filter": label, "param": f"{ms:.1f} ms/frame", **rates(rm, tnoise, tvalid, **sub)})
    table("ToF room (204x204): TP/FP rates (tp_amp: of amplitude noise, tp_fly: of flying/wrapped pixels)",
          trows, ["filter", "param", "tp", "fp", "tp_amp", "tp_fly"])
    out["tof_room"] = {"n_points": int(tvalid.sum()), "n_noise": int(tnoise.sum()), "rows": trows}

    p = pathlib.Path(args.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=1, default=float))
    print(f"\nwrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
