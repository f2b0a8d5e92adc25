"""The compiled CPU paths of ``segment()`` against the tensor code they replace, call by call
(one torch thread, the median of repeated calls after a warm-up; numba's compile is not timed):

* ``plane_from_moments`` (``fits_jit._planes_fit_kernel``) for 1 / 100 / 1000 regions;
* ``ransac_planes`` (``classify._ransac_planes_np``) on a noisy three-face staircase of 160x120 px;
* the block statistics ``cell_prefix`` with ``compile=False`` (``rings.cell_prefix_numba``) on a
  640x480 frame at blocks of 10 px and on a 710x640 mosaic at 5 px (the re-split's size on TUM).

Prints a table (ms per call, ratio) and writes ``benchmarks/results/segmentation_kernels.json``.

    .venv/bin/python benchmarks/bench_segmentation_kernels.py [--reps 20]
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
sys.path.insert(0, str(ROOT / "benchmarks"))
from _timing import median_time  # noqa: E402


def med_ms(f, reps: int) -> float:
    """Median wall ms of ``f()`` (after one warm-up call)."""
    return median_time(f, reps) * 1e3


def surface(H: int, W: int, seed: int = 0):
    """A gently curved, noisy surface at ~1.5 m with 10 % holes: ``P (1,3,H,W)`` float32, ``V``."""
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    z = 1.5 + 0.3 * torch.sin(u / 50) + 1e-3 * torch.randn(H, W, generator=g)
    P = torch.stack([(u - W / 2) / 500 * z, (v - H / 2) / 500 * z, z])[None]
    return P, torch.rand(1, 1, H, W, generator=g) > 0.1


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "segmentation_kernels.json"))
    A = ap.parse_args()
    torch.set_num_threads(1)
    from env3d_torch.segmentation import cells, classify, fits_jit, grg, rings

    if not (fits_jit.available() and rings.available()):
        raise SystemExit("numba not importable: nothing to compare")
    rows = {}

    def both(name, f, mods):
        """``f`` with the kernels, then with ``available()`` of ``mods`` returning False."""
        a = med_ms(f, A.reps)
        saved = [(m, m.available) for m in mods]
        for m, _ in saved:
            m.available = lambda: False
        try:
            b = med_ms(f, A.reps)
        finally:
            for m, av in saved:
                m.available = av
        rows[name] = {"compiled_ms": a, "tensor_ms": b, "ratio": b / a}

    rng = np.random.default_rng(0)
    for R in (1, 100, 1000):
        q = rng.normal(size=(R, 50, 3)) * np.array([1.0, 0.5, 0.01]) + np.array([0.2, 0.1, 1.5])
        n = torch.full((R,), 50.0, dtype=torch.float64)
        s1 = torch.from_numpy(q.sum(1))
        s2 = torch.from_numpy(np.einsum("rni,rnj->rij", q, q))
        both(f"plane_from_moments, {R} regions", lambda: grg.plane_from_moments(n, s1, s2), [fits_jit])

    # three noisy faces side by side (the RANSAC equality test's scene)
    H, W, f = 120, 160, 300.0
    g = torch.Generator().manual_seed(3)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    x, y = (u - W / 2) / f, (v - H / 2) / f
    z = torch.zeros(H, W, dtype=torch.float64)
    for k, (nv, dd) in enumerate([((0.0, 0.0, -1.0), 1.2), ((0.3, 0.0, -1.0), 1.35), ((-0.2, 0.25, -1.0), 1.1)]):
        nn = torch.tensor(nv, dtype=torch.float64)
        nn = nn / nn.norm()
        band = (u >= k * W // 3) & (u < (k + 1) * W // 3)
        z = torch.where(band, dd / -(nn[0] * x + nn[1] * y + nn[2]), z)
    z = z * (1 + 1e-3 * torch.randn(H, W, generator=g, dtype=torch.float64))
    Pf = torch.stack([x * z, y * z, z]).reshape(3, -1).float()
    sigf = torch.full((H * W,), 2e-3, dtype=torch.float64)
    idx = torch.arange(H * W)
    prm = grg.GRGParams()
    both("ransac_planes, 3 faces of 160x120 px",
         lambda: classify.ransac_planes(idx, Pf, sigf, H, W, prm, torch.Generator().manual_seed(7)), [fits_jit])

    for (Hh, Ww, c) in ((480, 640, 10), (710, 640, 5)):
        P, V = surface(Hh, Ww)
        both(f"cell_prefix eager, {Hh}x{Ww}, {c} px blocks", lambda: cells.cell_prefix(P, V, c, compile=False), [rings])

    print(f"{'call':58s} {'compiled ms':>11s} {'tensor ms':>10s} {'ratio':>6s}")
    for k, r in rows.items():
        print(f"{k:58s} {r['compiled_ms']:11.3f} {r['tensor_ms']:10.3f} {r['ratio']:6.1f}")
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps({"reps": A.reps, "rows": rows}, indent=1))
    print("wrote", A.out)


if __name__ == "__main__":
    main()
