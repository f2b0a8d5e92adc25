"""Learn a depth correction through env3d-torch from the planarity / cylindricity of refined primitives.

A synthetic sensor bends depth radially, ``z_obs = z * (1 + a1 rho^2 + a2 rho^4)`` with
``rho^2 = ((u - cx)/fx)^2 + ((v - cy)/fy)^2`` (a "depth bowl", the classic structured-light
distortion), plus Kinect noise. A tiny ``torch.nn.Module`` (two coefficients, the same model
form) corrects the raw depth; its output goes into ``Frames.from_depth`` (which keeps the graph),
the segments' primitives are refined by :func:`env3d_torch.refine_primitives` (differentiable),
and the loss is the mean squared depth-normalised residual of the points to their refined
primitives. No ground-truth depth is used for training -- only the fact that floors, walls,
boards and cylinders are planes and cylinders. Segment labels come from the renderer (they are
discrete; a segmenter run under ``torch.no_grad`` on the raw depth serves the same purpose).

Measured before/after on held-back frames: depth RMSE against the true depth (includes the
sensor noise), its systematic part (distortion x correction - 1 on noise-free depth), plane
residual RMS, cylinder radius error, and the recovered coefficients.

Usage: .venv/bin/python scripts/learn_depth_correction.py [--steps 60] [--train 6] [--test 6]
Writes benchmarks/results/eval_learning.json.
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

from env3d_torch import Frames  # noqa: E402
from env3d_torch.primitives import primitive_residuals, refine_primitives  # noqa: E402
from env3d_torch.primitives.scenes import (  # noqa: E402
    closed_form_segmentation, kinect_K, random_scene, render_primitives, structured_light_noise,
)


def rho2(K: torch.Tensor, H: int, W: int, dtype=torch.float32) -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    return ((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2


class RadialDepthCorrection(torch.nn.Module):
    """``z_corr = z * (1 + c1 rho^2 + c2 rho^4)``; ``rho2 (H, W)`` fixed, ``c`` learned (init 0)."""

    def __init__(self, rho2_map: torch.Tensor):
        super().__init__()
        self.register_buffer("rho2", rho2_map)
        self.c = torch.nn.Parameter(torch.zeros(2))

    def forward(self, depth: torch.Tensor) -> torch.Tensor:  # (B,1,H,W) metres
        f = 1 + self.c[0] * self.rho2 + self.c[1] * self.rho2 ** 2
        return depth * f


def make_frames(seeds, H, W, K, a, noise):
    r2 = rho2(K, H, W, torch.float64)
    zs, zt, labs, prims_all = [], [], [], []
    for sd in seeds:
        rng = np.random.default_rng(sd)
        prims = random_scene(rng, H, W)
        z, lab = render_primitives(K, H, W, prims)
        zd = z * (1 + a[0] * r2 + a[1] * r2 ** 2)
        zd = structured_light_noise(zd, noise, torch.Generator().manual_seed(sd))
        zs.append(zd.float())
        zt.append(z.float())
        labs.append(lab)
        prims_all.append(prims)
    return torch.stack(zs)[:, None], torch.stack(zt)[:, None], torch.stack(labs), prims_all


def fit_loss(model, depth_raw, K, labels, prims_all, iterations):
    """Depth-normalised squared residuals of the points to their refined primitives."""
    B = depth_raw.shape[0]
    z = model(depth_raw)
    fr = Frames.from_depth(z, K[None].float().expand(B, 3, 3))
    with torch.no_grad():  # initial descriptions (discrete choices + closed forms) need no graph
        seg = closed_form_segmentation(fr.detach(), labels, [[p["cls"] for p in pr] for pr in prims_all])
    ref = refine_primitives(fr, seg, iterations=iterations, loss="huber")
    r, m, zz, rows = primitive_residuals(fr, ref)
    u = r / zz.clamp_min(0.3) ** 2  # Kinect model: sigma ~ z^2
    per_seg = (u ** 2 * m).sum(1) / m.sum(1).clamp_min(1)
    return per_seg.mean(), fr, seg, ref


A_DIST = (0.0, 0.0)  # the synthetic distortion (set in main), for the systematic-error metric


def evaluate(model, depth_raw, depth_true, K, labels, prims_all, iterations):
    with torch.no_grad():
        loss, fr, seg, ref = fit_loss(model, depth_raw, K, labels, prims_all, iterations)
        valid = (depth_true > 0) & (fr.depth > 0)
        rmse = float(torch.sqrt(((fr.depth - depth_true) ** 2)[valid].mean()))
        # systematic part: the depth error the (distortion o correction) leaves on noise-free depth
        dist = 1 + A_DIST[0] * model.rho2 + A_DIST[1] * model.rho2 ** 2
        corr = 1 + model.c[0] * model.rho2 + model.c[1] * model.rho2 ** 2
        sys_err = depth_true * (dist * corr - 1)
        sys_rmse = float(torch.sqrt((sys_err ** 2)[valid].mean()))
        plane_rms, rad_err = [], []
        for b in range(fr.B):
            for s in ref[b].segments:
                if s.extra.get("degenerate"):
                    continue
                p = prims_all[b][s.id]
                if p["cls"] == "plane":
                    plane_rms.append(s.extra["rms"])
                else:
                    rad_err.append(abs(float(s.params["radius"]) - p["radius"]))
    return {"loss": float(loss), "depth_rmse_mm": rmse * 1e3, "systematic_depth_rmse_mm": sys_rmse * 1e3, "plane_rms_mm": float(np.mean(plane_rms)) * 1e3,
            "radius_err_mm": float(np.mean(rad_err)) * 1e3 if rad_err else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--H", type=int, default=120)
    ap.add_argument("--W", type=int, default=160)
    ap.add_argument("--train", type=int, default=6)
    ap.add_argument("--test", type=int, default=6)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--noise", type=float, default=1.0)
    ap.add_argument("--a1", type=float, default=0.04)
    ap.add_argument("--a2", type=float, default=-0.02)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/eval_learning.json"))
    A = ap.parse_args()
    torch.set_num_threads(A.threads)
    torch.manual_seed(0)
    H, W = A.H, A.W
    K = kinect_K(H, W)
    a = (A.a1, A.a2)
    global A_DIST
    A_DIST = a
    tr = make_frames(range(100, 100 + A.train), H, W, K, a, A.noise)
    te = make_frames(range(500, 500 + A.test), H, W, K, a, A.noise)
    model = RadialDepthCorrection(rho2(K, H, W))
    opt = torch.optim.Adam(model.parameters(), lr=A.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, A.steps)
    before = evaluate(model, te[0], te[1], K, te[2], te[3], A.iterations)
    t0 = time.perf_counter()
    hist = []
    for step in range(A.steps):
        opt.zero_grad()
        loss, *_ = fit_loss(model, tr[0], K, tr[2], tr[3], A.iterations)
        loss.backward()
        opt.step()
        sched.step()
        hist.append(float(loss.detach()))
        if step % 10 == 0 or step == A.steps - 1:
            print(f"step {step:3d} loss {float(loss):.4e} c = {model.c.detach().numpy().round(4).tolist()}")
    train_s = time.perf_counter() - t0
    after = evaluate(model, te[0], te[1], K, te[2], te[3], A.iterations)
    # the correction that would be exact to first order: 1/(1 + a1 r2 + a2 r4) ~ 1 - a1 r2 + (a1^2 - a2) r4
    ideal = [-a[0], a[0] ** 2 - a[1]]
    # speed: one refine call on the held-back batch with and without autograd
    z = model(te[0]).detach()
    fr = Frames.from_depth(z, K[None].float().expand(z.shape[0], 3, 3))
    seg = closed_form_segmentation(fr, te[2], [[p["cls"] for p in pr] for pr in te[3]])
    ts = {}
    for name, ctx in (("no_grad", torch.no_grad), ("grad", torch.enable_grad)):
        tt = []
        for _ in range(3):
            zz = z.clone().requires_grad_(name == "grad")
            f2 = Frames.from_depth(zz, fr.K)
            t1 = time.perf_counter()
            with ctx():
                refine_primitives(f2, seg, iterations=10)
            tt.append((time.perf_counter() - t1) * 1e3)
        ts[name] = float(np.median(tt))
    print(f"\nsynthetic distortion a = {a}, noise {A.noise} x Kinect, {A.train} training / {A.test} held-back frames {H}x{W}")
    print(f"{'held-back frames':22s} {'before':>10s} {'after':>10s}")
    for k in before:
        print(f"{k:22s} {before[k]:10.4f} {after[k]:10.4f}")
    print(f"learned c = {model.c.detach().numpy().round(4).tolist()}  (first-order inverse {np.round(ideal, 4).tolist()})")
    print(f"training {A.steps} steps: {train_s:.1f} s; refine of {A.test} frames, 10 iterations: "
          f"no_grad {ts['no_grad']:.1f} ms, with graph {ts['grad']:.1f} ms ({A.threads} thread(s), shared CPU)")
    out = {"args": vars(A), "before": before, "after": after, "learned_c": model.c.detach().tolist(), "first_order_inverse": ideal,
           "loss_history": hist, "train_seconds": train_s, "refine_ms": ts}
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
