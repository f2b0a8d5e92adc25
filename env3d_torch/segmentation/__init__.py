"""GRG segmentation of depth frames into planes, cylinders and other segments.

Entry point: :func:`segment` (``env3d_torch.segment``). Stages: :mod:`.cells` (block moments),
:mod:`.grg` (parallel growing), :mod:`.graph` (segment graph and refinement merges),
:mod:`.classify` (normal PCA classes, curved surfaces), :mod:`.describe` (records),
:mod:`.contours` (hull polygons), :mod:`.ransac` (circle / plane fits), :mod:`.reference`
(sequential Algorithm 9 for small images), :mod:`.baselines` (ERS, Open3D).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import torch

from .._threads import torch_threads

from ..types import SegmentationResult
from .grg import GRGParams, grg_frames, fast_normals

__all__ = ["segment", "GRGParams", "grg_segment", "DEFAULTS"]

#: keyword arguments of :func:`segment` and their defaults (the hydra group
#: ``configs/segmentation/default.yaml`` has exactly these keys)
DEFAULTS: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(GRGParams)}
DEFAULTS.update({"mode": "full", "hulls": True, "colors": True, "return_normals": False, "eps_px": 1.5, "num_threads": 1,
                 "workers": 1})

_INT = {"s_min", "s_min_plane", "cell", "layer_radius", "bridge_gap", "cell_iters", "fill_iters", "reclaim_iters", "reclaim_refits", "seed", "num_threads",
        "workers"}
_BOOL = {"classify", "resplit", "connected", "layers", "hulls", "colors", "return_normals"}


def _check(kw: dict) -> dict:
    for k, v in kw.items():
        if k not in DEFAULTS:
            raise TypeError(f"segment() got an unknown keyword argument {k!r}; known: {sorted(DEFAULTS)}")
        if k == "mode":
            if v not in ("full", "planes"):
                raise ValueError(f"mode must be 'full' or 'planes', got {v!r}")
            continue
        if k == "compile":
            if v is not None and not isinstance(v, bool):
                raise TypeError(f"compile must be None, True or False, got {v!r}")
            continue
        if k in _BOOL:
            if not isinstance(v, bool):
                raise TypeError(f"{k} must be a bool, got {type(v).__name__}")
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError(f"{k} must be a number, got {type(v).__name__}")
        if k in _INT and int(v) != v:
            raise TypeError(f"{k} must be an int, got {v!r}")
        if not math.isfinite(float(v)):
            raise ValueError(f"{k} must be finite, got {v}")
    out = dict(DEFAULTS)
    out.update(kw)
    lim = {"alpha_th": (0, math.pi), "s_th": (0, 1), "d_th": (-1, 1)}
    for k, (lo, hi) in lim.items():
        if not lo <= float(out[k]) <= hi:
            raise ValueError(f"{k} must lie in [{lo}, {hi}], got {out[k]}")
    for k in ("k_rms", "k_px", "k_merge", "k_fill", "jump_k", "eps_px", "plane_ratio", "cyl_ratio"):
        if float(out[k]) <= 0:
            raise ValueError(f"{k} must be > 0, got {out[k]}")
    if not 0 <= int(out["bridge_gap"]) <= 10:
        raise ValueError(f"bridge_gap must lie in [0, 10] pixels, got {out['bridge_gap']}")
    if float(out["bridge_rms"]) < 1:
        raise ValueError(f"bridge_rms must be >= 1, got {out['bridge_rms']}")
    if float(out["layer_sep"]) <= 0:
        raise ValueError(f"layer_sep must be > 0, got {out['layer_sep']}")
    if not 1 <= int(out["layer_radius"]) <= 10:
        raise ValueError(f"layer_radius must lie in [1, 10] pixels, got {out['layer_radius']}")
    for k in ("sigma_a", "sigma_0", "s_min", "s_min_plane", "cell_iters", "fill_iters", "reclaim_iters", "reclaim_refits", "seed", "num_threads",
              "workers"):
        if float(out[k]) < 0:
            raise ValueError(f"{k} must be >= 0, got {out[k]}")
    for k in ("k_step", "strip_var", "k_fit", "eiv_var", "cyl_sagitta"):
        if float(out[k]) < 0:
            raise ValueError(f"{k} must be >= 0 (0 = off), got {out[k]}")
    if not 0.0 < float(out["strip_keep"]) <= 1.0:
        raise ValueError(f"strip_keep must lie in (0, 1] (1 = off), got {out['strip_keep']}")
    if int(out["cell"]) < 2:
        raise ValueError(f"cell must be >= 2 pixels, got {out['cell']}")
    if float(out["sigma_a"]) == 0 and float(out["sigma_0"]) == 0:
        raise ValueError("sigma_a and sigma_0 must not both be 0")
    for k in _INT:
        out[k] = int(out[k])
    return out


_threads = torch_threads  # shared context manager (env3d_torch/_threads.py)


def grg_segment(points: torch.Tensor, valid: torch.Tensor, K: torch.Tensor, color: torch.Tensor | None = None,
                **overrides) -> list[SegmentationResult]:
    """GRG on point images: ``points (B,3,H,W)`` metres, ``valid (B,1,H,W)`` bool, ``K (B,3,3)``,
    optional ``color (B,3,H,W)``. Same keywords and result as :func:`segment`."""
    from .._checks import check_points, check_K, check_shape
    from .describe import describe_frame

    check_points(points)
    B, _, H, W = points.shape
    check_shape(valid, "valid", (B, 1, H, W))
    if valid.dtype != torch.bool:
        raise TypeError(f"valid must be a bool tensor, got {valid.dtype}")
    check_K(K, batch=B)
    o = _check(overrides)
    from .. import _workers

    w = _workers.resolve_workers(o["workers"], B)
    if (w > 1 and points.device.type == "cpu" and _workers.parallel_available()
            and not (points.requires_grad or (color is not None and color.requires_grad))):
        # frames in parallel processes (the caller among them); every frame is independent, so
        # the results are those of one frame after another
        kw = dict(overrides, workers=1)
        parts = [((points[b:b + 1], valid[b:b + 1], K[b:b + 1], None if color is None else color[b:b + 1]), kw) for b in range(B)]
        return [r[0] for r in _workers.run_parts(grg_segment, parts, w)]
    fields = {f.name for f in dataclasses.fields(GRGParams)}
    prm = GRGParams(**{k: v for k, v in o.items() if k in fields})
    if o["mode"] == "planes":
        prm.classify = False
    # the stages are many small tensor ops: intra-op threading costs more than it gains,
    # and on a shared CPU it is much slower (measured, docs/results_segmentation.md)
    Kd = K.to(points.dtype)
    out = []
    with _threads(o["num_threads"]):
        # frame by frame, each described right after its stages (its images still in the cache:
        # a batch costs per frame what a single frame costs)
        for b in range(B):
            t0 = time.perf_counter()
            f = grg_frames(points[b:b + 1], valid[b:b + 1], Kd[b:b + 1], prm)[0]
            t1 = time.perf_counter()
            nrm = None
            if o["return_normals"]:
                try:  # the project's NNB normals (env3d_torch.normals), else the private box-filter ones
                    from ..normals import normals as _normals

                    nrm = _normals(points[b:b + 1].detach() * valid[b:b + 1], method="nnb", num_threads=None)[0][0]
                except Exception:  # pragma: no cover - only if the normals stage is unavailable
                    nrm = fast_normals(points[b:b + 1].detach(), valid[b:b + 1], max(2, prm.cell // 2))[0][0]
            segs = describe_frame(f, points[b], Kd[b], color[b] if (color is not None and o["colors"]) else None,
                                  hulls=o["hulls"], eps_px=float(o["eps_px"]), k_fit=float(prm.k_fit))
            meta = dict(f.meta)
            meta["params"] = {k: o[k] for k in DEFAULTS}
            meta["time_ms"] = {"grg": (t1 - t0) * 1e3, "describe": (time.perf_counter() - t1) * 1e3}
            out.append(SegmentationResult(labels=f.labels, segments=segs, normals=nrm, meta=meta))
    return out


def segment(frames, **overrides) -> list[SegmentationResult]:
    """Segment a batch of depth frames into planes, cylinders and other segments (GRG).

    Args:
        frames: :class:`env3d_torch.Frames` (depth ``(B,1,H,W)`` metres, ``K (B,3,3)``, optional
            colour).
        **overrides: thresholds, see :data:`DEFAULTS` and ``configs/segmentation/default.yaml``:
            ``alpha_th`` (rad, 0.611) mean-normal angle (6.53); ``s_th`` (share, 0.873) of smooth
            border pairs for a merge (6.55); ``d_th`` (cosine, 0.9) smooth normal pair (6.54,
            reference implementation); ``s_min`` (px, 150) minimum segment; ``s_min_plane`` (px, 150)
            minimum for a verified plane; ``cell`` (px, 10 at 640x480, scaled with the image) block size; ``k_rms``/``k_px``/
            ``k_merge``/``k_fill`` noise multiples; ``reclaim_iters`` (rings, 8) of the boundary
            reclamation (0 = off); ``reclaim_refits`` (2) plane refits from the reclaimed pixels,
            each followed by another reclamation; ``sigma_a`` (1/m, 1.425e-3), ``sigma_0`` (m, 2e-4)
            depth-noise model; ``jump_k`` depth-jump threshold in pixel footprints; ``mode``
            ("full" | "planes": no cylinder / curved classification, only plane segments, the rest
            unlabelled), ``resplit`` (True; False skips the half-block re-split and RANSAC planes of
            complex components: with ``mode="planes"`` the fastest path, fewer small planes),
            ``connected`` (True: a segment left in several 4-connected pieces of at least
            ``s_min`` pixels becomes one segment per such piece, smaller pieces stay with its
            largest piece; :mod:`.connectivity`; ``bridge_gap`` (px, 2) two pieces of one plane
            stay one segment where an on-plane path across a gap at most ``bridge_gap`` px wide
            links them and one plane fits both, ``bridge_rms`` (1.1) the bound of that
            joint fit's RMS over the pieces' pooled RMS; 0 = off), ``layers`` (True: a plane segment whose
            smoothed residual field is bimodal, two faces a step apart, is split; ``layer_sep``
            (4.5) the separation it needs, ``layer_radius`` (px, 2) the smoothing window;
            :mod:`.layers`), ``classify``, ``hulls``, ``colors``, ``return_normals``;
            ``workers`` (1): processes for the frames of a batch, the caller among them (0 = one
            per CPU core; Linux ``fork``, the main thread, CPU, inputs without gradients, else the caller runs
            every frame; the same results as one frame after another; see
            :mod:`env3d_torch._workers`);
            ``compile`` (``None`` = on the CPU with numba the compiled numba block statistics,
            within ~1-2 ms of the ``torch.compile`` kernel per 640x480 frame and without its compile; elsewhere that
            kernel for frames of >= 100k pixels from the 3rd frame of one size in a process;
            ``True`` = the ``torch.compile`` kernel from the first frame, ``False`` = never; same
            results to float rounding; compiling costs 5-8 s once per process and frame size,
            15-30 s without inductor's disk cache).

    Returns:
        one :class:`~env3d_torch.types.SegmentationResult` per frame: ``labels (H,W)`` int64
        (``-1`` none), ``segments`` (:class:`~env3d_torch.types.Segment`), ``normals`` when
        requested, ``meta`` (noise scale, timings, parameters).

    Raises:
        TypeError: ``frames`` is not :class:`Frames`, an unknown keyword, a wrong type.
        ValueError: a threshold out of range.
    """
    from ..frames import Frames
    from ..camera import unproject

    if not isinstance(frames, Frames):
        raise TypeError(f"frames must be env3d_torch.Frames, got {type(frames).__name__}")
    o = _check(overrides)
    from .._malloc import tune_malloc

    tune_malloc()  # image-sized buffers reused from the heap, not re-mapped (env3d_torch/_malloc.py)
    with _threads(o["num_threads"]):  # the unprojection too (a full-image op: 6x slower on 2 threads)
        points = unproject(frames) * frames.valid
        return grg_segment(points, frames.valid, frames.K, frames.color, **overrides)
