"""Depth-image noise filters (SPEC 4.3, dissertation 6.3) and the filter cascade.

Every filter takes a batched depth image ``(B, 1, H, W)`` in metres (``0`` = invalid) and
returns ``(filtered_depth, removed)``:

* ``filtered_depth``: ``(B, 1, H, W)``, same dtype/device as the input, ``0`` where a pixel was
  removed; it keeps the autograd graph (kept pixels carry the input's gradient).
* ``removed``: ``(B, 1, H, W)`` bool, ``True`` where the pixel was valid and is now ``0``.

Filters
-------
* :func:`passthrough_filter` -- drop ``z`` outside ``[z_min, z_max]`` (structured light: 5 m).
* :func:`amplitude_filter` -- ToF, eq. 6.2: drop ``A < a_th``.
* :func:`jump_edge_filter` -- ToF flying pixels, eq. 6.3 over the 8 neighbours.
* :func:`speckle_filter` -- the source's Algorithm 2: 4-connected regions joined where the
  Euclidean 3-D distance of neighbours is ``< d_th``; regions with ``< s_min`` pixels dropped.
  Exact, computed as connected components of a "split" grid with OpenCV (or scipy / a pure
  torch label propagation for other devices).
* :func:`statistical_outlier_filter` -- baseline, eq. 4.18-4.19 on the ordered (pixel)
  neighbourhood.

Cascade
-------
:func:`filter_depth` runs a cascade on :class:`~env3d_torch.Frames` (ToF: jump edge ->
amplitude -> speckle, 6.3.3; structured light: passthrough 5 m, 7.x) and returns new frames plus
the union of the removed masks. :class:`DepthFilter` is a thin ``nn.Module`` holding a cascade.
"""
from __future__ import annotations

import math
import threading
import warnings
from collections import OrderedDict
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ._checks import check_depth, check_float, check_int, check_K, check_positive, check_shape
from .camera import pixel_rays

__all__ = [
    "passthrough_filter",
    "amplitude_filter",
    "jump_edge_angle",
    "jump_edge_filter",
    "speckle_labels",
    "speckle_filter",
    "mean_neighbor_distance",
    "statistical_outlier_filter",
    "filter_depth",
    "DepthFilter",
    "CASCADES",
    "FILTERS",
]

#: Source default for the jump-edge threshold: 170 deg (the source group's ToF filter setting,
#: ``upper_angle_deg = 170``), in radians.
XI_TH_DEFAULT = math.radians(170.0)


# --------------------------------------------------------------------------- helpers
def _apply(depth: Tensor, removed: Tensor) -> Tensor:
    """Zero removed pixels, keeping the graph for the others."""
    return torch.where(removed, torch.zeros((), dtype=depth.dtype, device=depth.device), depth)


def _check_K_for(depth: Tensor, K: Tensor) -> Tensor:
    check_K(K, "K", batch=depth.shape[0])
    if (K[:, 0, 0] <= 0).any() or (K[:, 1, 1] <= 0).any():
        raise ValueError("K must have positive focal lengths fx, fy")
    return K


def _pair_slices(dy: int, dx: int, H: int, W: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices ``(a, b)`` so that pixel ``a[i]`` and ``b[i]`` are neighbours at offset (dy, dx)."""
    def rng(d: int, n: int) -> tuple[slice, slice]:
        if d >= 0:
            return slice(0, n - d), slice(d, n)
        return slice(-d, n), slice(0, n + d)

    ya, yb = rng(dy, H)
    xa, xb = rng(dx, W)
    return (ya, xa), (yb, xb)


_GEOM_CACHE: "OrderedDict[tuple, tuple[Tensor, dict]]" = OrderedDict()
_GEOM_CACHE_SIZE = 16


def _forward_offsets(r: int) -> list[tuple[int, int]]:
    """Half of the (2r+1)^2 - 1 window offsets; the other half are their negatives."""
    return [(dy, dx) for dy in range(0, r + 1) for dx in range(-r, r + 1) if dy > 0 or dx > 0]


def _ray_geometry(K: Tensor, H: int, W: int, r: int, dtype: torch.dtype) -> tuple[Tensor, dict]:
    """Depth-independent ray geometry, cached per camera.

    Returns ``ray_norm`` ``(B,1,H,W)`` (range = depth * ray_norm) and, for every forward offset
    ``(dy, dx)`` of the radius-``r`` window, ``(sin^2 phi, 4 sin^2(phi/2))`` on the overlap of the
    pixel pairs (``phi`` = angle between the two pixel rays), computed in float64.
    """
    Kd = K.detach()
    key = (Kd.device, dtype, H, W, r, tuple(Kd[:, :2, :].reshape(-1).tolist()))
    hit = _GEOM_CACHE.get(key)
    if hit is not None:
        _GEOM_CACHE.move_to_end(key)
        return hit
    rays = pixel_rays(Kd.to(torch.float64), H, W)
    nrm = rays.norm(dim=1, keepdim=True)
    u = rays / nrm
    pairs = {}
    for dy, dx in _forward_offsets(r):
        a, b = _pair_slices(dy, dx, H, W)
        ua, ub = u[:, :, a[0], a[1]], u[:, :, b[0], b[1]]
        sin2 = torch.linalg.cross(ua, ub, dim=1).pow(2).sum(1, keepdim=True)
        half = (ub - ua).pow(2).sum(1, keepdim=True)  # |ua - ub|^2 = 4 sin^2(phi / 2), no cancellation
        pairs[(dy, dx)] = (sin2.to(dtype), half.to(dtype))
    out = (nrm.to(dtype), pairs)
    _GEOM_CACHE[key] = out
    if len(_GEOM_CACHE) > _GEOM_CACHE_SIZE:
        _GEOM_CACHE.popitem(last=False)
    return out


def _np_ok(*ts: Tensor) -> bool:
    """NumPy views can be used for the bool passes (CPU, float32/64). NumPy's compares into bool
    arrays are several times faster than torch's on CPU (measured 0.02 vs 0.2 ms on 640x480)."""
    return all(t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64, torch.bool) for t in ts)


def _lt_into(out: Tensor, x: Tensor, y, accumulate: bool = False) -> None:
    """``out = x < y`` (or ``out |= x < y`` with ``accumulate``), ``out`` a bool (strided) view;
    ``y`` a tensor or float. Uses NumPy views on CPU."""
    if _np_ok(out, x) and (not isinstance(y, Tensor) or _np_ok(y)):
        o = out.numpy()
        yn = y.numpy() if isinstance(y, Tensor) else y
        if accumulate:
            o |= np.less(x.numpy(), yn)
        else:
            np.less(x.numpy(), yn, out=o)
    elif accumulate:
        out |= x < y
    else:
        torch.lt(x, y, out=out)


def _pair_terms(rng: Tensor, half: Tensor, a, b) -> tuple[Tensor, Tensor, Tensor]:
    """Ranges ``r_p``, ``r_q`` and ``||q - p||^2`` of the pixel pairs ``(a, b)`` (law of cosines,
    written as ``(r_q - r_p)^2 + r_p r_q 4 sin^2(phi/2)`` to avoid cancellation)."""
    ra, rb = rng[:, :, a[0], a[1]], rng[:, :, b[0], b[1]]
    e2 = rb - ra
    e2.mul_(e2)  # in-place ops: several times faster than the out-of-place expression on strided views
    t = ra * rb
    t.mul_(half)
    e2.add_(t)
    return ra, rb, e2


#: On CPU, frames are processed in chunks of at most this many pixels (whole frames, at least
#: one): a batch then runs at about the per-frame speed of a single frame instead of losing the
#: CPU caches on multi-MB temporaries (B=8 at 640x480 was ~20-40 % slower per frame unchunked).
#: Results are identical; other devices get the whole batch at once.
CHUNK_PIXELS = 1 << 17


def _chunked(fn, depth: Tensor, *per_frame: Tensor) -> tuple[Tensor, Tensor]:
    """Run ``fn(depth_chunk, *per_frame_chunks) -> (filtered, removed)`` over frame chunks, or
    ``None`` when the batch fits in one chunk."""
    B, _, H, W = depth.shape
    step = max(1, CHUNK_PIXELS // max(1, H * W))
    if B <= step or depth.device.type != "cpu":  # accelerators want the whole batch at once
        return None
    outs = [fn(depth[i:i + step], *(t[i:i + step] for t in per_frame)) for i in range(0, B, step)]
    return torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])


# --------------------------------------------------------------------------- passthrough
def passthrough_filter(depth: Tensor, z_min: float = 0.0, z_max: float = 5.0) -> tuple[Tensor, Tensor]:
    """Drop pixels whose depth ``z`` lies outside ``[z_min, z_max]`` (SPEC 4.3, source 7.x).

    Args:
        depth: ``(B, 1, H, W)`` float, metres, ``0`` = invalid.
        z_min: m, smallest kept depth (source: 0, i.e. keep everything near).
        z_max: m, largest kept depth (source: 5 m for structured-light cameras, whose far
            values are extremely noisy).

    Returns:
        ``(filtered_depth (B,1,H,W), removed (B,1,H,W) bool)``.
    """
    check_depth(depth)
    z_min = check_positive(z_min, "z_min", allow_zero=True)
    z_max = check_positive(z_max, "z_max")
    if z_max < z_min:
        raise ValueError(f"z_max must be >= z_min, got z_min={z_min}, z_max={z_max}")
    d = depth.detach()
    removed = (d > 0) & ((d < z_min) | (d > z_max))
    return _apply(depth, removed), removed


# --------------------------------------------------------------------------- amplitude
def amplitude_filter(depth: Tensor, amplitude: Tensor | None, a_th: float = 0.03) -> tuple[Tensor, Tensor]:
    """ToF amplitude filter (eq. 6.2): drop pixels with amplitude ``A < a_th``.

    Args:
        depth: ``(B, 1, H, W)`` float, metres.
        amplitude: ``(B, 1, H, W)`` float amplitude (sensor units; the source's threshold is for
            amplitudes normalised to ``[0, 1]``). Required: ``None`` raises ``ValueError``.
        a_th: amplitude threshold (source optimum 0.03: ~100 % of amplitude noise removed,
            < 5 % false removals).

    Returns:
        ``(filtered_depth, removed)``, both ``(B, 1, H, W)``.
    """
    check_depth(depth)
    if amplitude is None:
        raise ValueError("amplitude is required for the amplitude filter (frames carry no amplitude)")
    check_float(amplitude, "amplitude")
    check_shape(amplitude, "amplitude", tuple(depth.shape))
    a_th = float(a_th)
    if not math.isfinite(a_th):
        raise ValueError(f"a_th must be finite, got {a_th}")
    a = amplitude.detach().to(depth.device)
    removed = (depth.detach() > 0) & ~(a >= a_th)  # NaN amplitude counts as too low
    return _apply(depth, removed), removed


# --------------------------------------------------------------------------- jump edge
def _jump_edge_sin2(depth: Tensor, K: Tensor, s2_th: float | None = None):
    """Eq. 6.3 over the 8 neighbours, from ranges and the cached ray angles.

    For pixel ``p`` and neighbour ``q`` the angle ``theta`` at ``p`` in the triangle (optical
    centre O, p, q) obeys the law of sines ``sin(theta) = ||q|| sin(phi) / ||q - p||`` (eq. 6.3,
    ``phi`` = angle between the two pixel rays); ``||q - p||`` follows from the law of cosines.
    With ``s2_th`` given, returns the bool mask ``min_k sin^2(theta_k) < s2_th`` (``(B,1,H,W)``,
    valid pixels only); otherwise the ``(B,1,H,W)`` minimum of ``sin^2(theta_k)`` over the valid
    neighbours (``1`` where invalid or without valid neighbours).
    """
    B, _, H, W = depth.shape
    z = depth.detach()
    valid = z > 0
    nrm, pairs = _ray_geometry(K, H, W, 1, z.dtype)
    # invalid pixels get an infinite range: every pair test with them is then False (inf < inf or
    # NaN), except for an invalid p with a valid q, which the final ``& valid`` drops.
    rng = (z * nrm).masked_fill_(~valid, float("inf"))
    if s2_th is not None:
        out = torch.zeros_like(valid)
    else:
        out = torch.ones_like(z)
    for (dy, dx), (sin2, half) in pairs.items():
        a, b = _pair_slices(dy, dx, H, W)
        ra, rb, e2 = _pair_terms(rng, half, a, b)
        if s2_th is not None:
            lim = e2 * s2_th  # sin^2(theta) < s2_th  <=>  r_other^2 sin^2(phi) < s2_th ||q - p||^2
            t = rb * rb
            _lt_into(out[:, :, a[0], a[1]], t.mul_(sin2), lim, accumulate=True)
            t = ra * ra
            _lt_into(out[:, :, b[0], b[1]], t.mul_(sin2), lim, accumulate=True)
        else:
            va, vb = valid[:, :, a[0], a[1]], valid[:, :, b[0], b[1]]
            both = va & vb & (e2 > 0)
            one = torch.ones_like(e2)
            inv = 1.0 / torch.where(both, e2, one)
            sa = torch.where(both, (rb * rb * sin2 * inv).clamp(max=1.0), one)
            sb = torch.where(both, (ra * ra * sin2 * inv).clamp(max=1.0), one)
            out[:, :, a[0], a[1]] = torch.minimum(out[:, :, a[0], a[1]], sa)
            out[:, :, b[0], b[1]] = torch.minimum(out[:, :, b[0], b[1]], sb)
    return out & valid if s2_th is not None else out


def jump_edge_angle(depth: Tensor, K: Tensor) -> Tensor:
    """Jump-edge angle ``xi`` per pixel (eq. 6.3), radians, ``(B, 1, H, W)``.

    Eq. 6.3's ``arcsin(||q_k|| / ||q_k - p|| sin phi)`` is the triangle angle at ``p`` between the
    viewing ray and the line to neighbour ``q_k``, folded to ``[0, pi/2]``: ~90 deg on a surface
    facing the camera, ~0 for a flying pixel whose neighbour lies along its ray. This library
    reports the obtuse side, ``xi = max_k (pi - arcsin(...))`` in ``[pi/2, pi]``, so that the
    source's rule "remove if ``xi > xi_th``" with its setting ``xi_th = 170 deg`` removes pixels
    whose connecting line to some neighbour is within 10 deg of the viewing ray, and a larger
    ``xi_th`` is more conservative (SPEC 4.3). ``pi/2`` where invalid / no valid neighbour.
    """
    check_depth(depth)
    _check_K_for(depth, K)
    return math.pi - torch.asin(_jump_edge_sin2(depth, K).sqrt())


def jump_edge_filter(depth: Tensor, K: Tensor, xi_th: float = XI_TH_DEFAULT) -> tuple[Tensor, Tensor]:
    """ToF jump-edge ("flying pixel") filter, eq. 6.3 over the 8 neighbours.

    A valid pixel is removed if ``xi > xi_th`` (see :func:`jump_edge_angle` for the definition of
    ``xi``), i.e. if the line to some valid 8-neighbour makes an angle smaller than
    ``pi - xi_th`` with the pixel's viewing ray. Pixels directly on the edge are removed too
    (as in the source). Invalid neighbours and neighbours outside the image are ignored.

    Args:
        depth: ``(B, 1, H, W)`` float, metres.
        K: ``(B, 3, 3)`` intrinsics.
        xi_th: radians in ``[pi/2, pi]``; source setting 170 deg (2.967 rad). Larger = more
            conservative (``pi`` removes nothing).

    Returns:
        ``(filtered_depth, removed)``, both ``(B, 1, H, W)``.
    """
    check_depth(depth)
    _check_K_for(depth, K)
    xi_th = float(xi_th)
    if not (math.pi / 2 <= xi_th <= math.pi):
        raise ValueError(f"xi_th must be in [pi/2, pi] radians, got {xi_th}")
    B, _, H, W = depth.shape
    if xi_th >= math.pi:
        removed = torch.zeros_like(depth, dtype=torch.bool)
    elif B > max(1, CHUNK_PIXELS // max(1, H * W)) and depth.device.type == "cpu":
        # CPU frame chunks (see CHUNK_PIXELS): masks into the batch mask, one zeroing pass
        step = max(1, CHUNK_PIXELS // max(1, H * W))
        removed = torch.empty((B, 1, H, W), dtype=torch.bool)
        for i in range(0, B, step):
            removed[i:i + step] = _jump_edge_sin2(depth[i:i + step], K[i:i + step], s2_th=math.sin(xi_th) ** 2)
    else:
        removed = _jump_edge_sin2(depth, K, s2_th=math.sin(xi_th) ** 2)
    return _apply(depth, removed), removed


# --------------------------------------------------------------------------- speckle
def _speckle_joins(depth: Tensor, K: Tensor, d_th: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Split grid ``G`` ``(B, 2H, 2W-1)`` bool on the input's device, plus its views: valid mask
    ``(B,H,W)`` (even/even cells), horizontal joins ``(B,H,W-1)`` (even/odd cells) and vertical
    joins ``(B,H-1,W)`` (odd/even cells). A pair is joined iff both pixels are valid and their
    Euclidean 3-D distance is ``< d_th``. Odd/odd cells and each frame's last row stay ``False``.

    The 4-connected components of ``G`` are exactly the speckle regions; so are its 8-connected
    ones (a diagonal step in ``G`` joins a horizontal and a vertical join cell that share a
    pixel, or touches an always-empty odd/odd cell).
    """
    B, _, H, W = depth.shape
    z = depth.detach()
    G = torch.zeros((B, 2 * H, max(2 * W - 1, 0)), dtype=torch.bool, device=z.device)
    valid = G[:, 0::2, 0::2]
    jh = G[:, 0::2, 1::2]
    jv = G[:, 1:max(2 * H - 1, 0):2, 0::2]
    if B * H * W == 0:
        return G, valid, jh, jv
    nrm, pairs = _ray_geometry(K, H, W, 1, z.dtype)
    rng = z * nrm
    # invalid pixels get an infinite range, so that any pair with one is never joined (inf or NaN)
    if _np_ok(z, G):
        np.greater(z[:, 0].numpy(), 0, out=valid.numpy())
        np.copyto(rng[:, 0].numpy(), np.inf, where=~valid.numpy())
    else:
        torch.gt(z[:, 0], 0, out=valid)
        rng.masked_fill_(z <= 0, float("inf"))
    d2 = d_th * d_th
    for off, out in (((0, 1), jh), ((1, 0), jv)):
        a, b = _pair_slices(*off, H, W)
        _, _, e2 = _pair_terms(rng, pairs[off][1], a, b)
        _lt_into(out, e2[:, 0], d2)  # written straight into the grid
    return G, valid, jh, jv


def _grid_numpy(G: Tensor) -> np.ndarray:
    """``(B*2H, 2W-1)`` uint8 view of the split grid for OpenCV / scipy (zero copy on CPU)."""
    B, H2, W2 = G.shape
    return G.cpu().numpy().view(np.uint8).reshape(B * H2, W2)


_TLS = threading.local()


def _cc_opencv(G: Tensor) -> np.ndarray:
    """Even/even cells of the OpenCV labels of ``G``: ``(B,H,W)`` int32, ``0`` = invalid.
    The returned array is a fresh copy (the label image is a reused per-thread buffer, which
    saves the page faults of a new multi-MB allocation per call)."""
    import cv2

    B, H2, W2 = G.shape
    img = _grid_numpy(G)
    buf = getattr(_TLS, "cc_labels", None)
    if buf is None or buf.shape != img.shape:
        buf = np.empty(img.shape, dtype=np.int32)
        _TLS.cc_labels = buf
    # 8-connectivity is exact on the split grid (see _speckle_joins) and faster in OpenCV
    _, lab = cv2.connectedComponents(img, labels=buf, connectivity=8, ltype=cv2.CV_32S)
    return np.ascontiguousarray(lab.reshape(B, H2, W2)[:, 0::2, 0::2])


def _cc_scipy(G: Tensor) -> np.ndarray:
    from scipy import ndimage

    B, H2, W2 = G.shape
    lab, _ = ndimage.label(_grid_numpy(G))  # default structure = 4-connectivity
    return lab.reshape(B, H2, W2)[:, 0::2, 0::2]


def _cc_torch(valid: Tensor, jh: Tensor, jv: Tensor, max_iter: int | None = None) -> Tensor:
    """Device-agnostic connected components: min-label propagation over the joins with pointer
    jumping (labels are flat pixel indices; invalid pixels get ``-1``)."""
    B, H, W = valid.shape
    n = B * H * W
    idx = torch.arange(n, device=valid.device).view(B, H, W)
    big = torch.full_like(idx, n)
    lab = torch.where(valid, idx, big)
    max_iter = max_iter or (H * W + 1)
    for _ in range(max_iter):
        new = lab.clone()
        l_, r_ = lab[:, :, :-1], lab[:, :, 1:]
        new[:, :, :-1] = torch.where(jh, torch.minimum(new[:, :, :-1], r_), new[:, :, :-1])
        new[:, :, 1:] = torch.where(jh, torch.minimum(new[:, :, 1:], l_), new[:, :, 1:])
        u_, d_ = lab[:, :-1, :], lab[:, 1:, :]
        new[:, :-1, :] = torch.where(jv, torch.minimum(new[:, :-1, :], d_), new[:, :-1, :])
        new[:, 1:, :] = torch.where(jv, torch.minimum(new[:, 1:, :], u_), new[:, 1:, :])
        # pointer jumping: follow label -> label of that pixel until stable
        flat = new.view(-1)
        for _ in range(64):
            jumped = torch.where(flat < n, flat[flat.clamp(max=n - 1)], flat)
            if torch.equal(jumped, flat):
                break
            flat = jumped
        new = flat.view(B, H, W)
        if torch.equal(new, lab):
            break
        lab = new
    return torch.where(valid, lab, torch.full_like(lab, -1))


def speckle_labels(depth: Tensor, K: Tensor, d_th: float = 0.2, backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Speckle regions (Algorithm 2): 4-connected regions of valid pixels where neighbours are
    joined if their Euclidean 3-D distance is ``< d_th``.

    Args:
        depth: ``(B, 1, H, W)`` float, metres.
        K: ``(B, 3, 3)`` intrinsics.
        d_th: m, join distance (source optimum 0.2 m).
        backend: ``"opencv"`` (``cv2.connectedComponents`` on the split grid, the fastest; the
            bool join masks go to the CPU and the result comes back to the input's device),
            ``"scipy"`` (same grid, ``scipy.ndimage.label``), ``"torch"`` (min-label propagation
            with pointer jumping, stays on the input's device; slower on CPU, worst case
            O(region diameter) iterations) or ``"auto"`` (= opencv). All give the same regions.

    Returns:
        ``labels`` ``(B, H, W)`` int64 region ids (arbitrary, unique over the batch; ``-1`` where
        invalid) and ``sizes`` ``(B, 1, H, W)`` int64 pixel count of each pixel's region
        (``0`` where invalid). Both on the input's device.
    """
    lab, sizes, _ = _speckle_components(depth, K, d_th, backend)
    dev = depth.device
    if isinstance(lab, np.ndarray):
        sz = torch.from_numpy(sizes[lab].astype(np.int64)).to(dev)
        lab = torch.from_numpy(lab.astype(np.int64)).to(dev) - 1
    else:
        sz = torch.where(lab >= 0, sizes[lab.clamp_min(0)], torch.zeros_like(lab))
    return lab, sz[:, None]


def _speckle_components(depth: Tensor, K: Tensor, d_th: float, backend: str):
    """-> (labels, sizes, kind): OpenCV/scipy give NumPy ``(B,H,W)`` int32 labels with ``0`` =
    invalid and ``sizes[label]`` (``sizes[0] = 0``); torch gives ``(B,H,W)`` int64 labels with
    ``-1`` = invalid and ``sizes`` indexed by label."""
    check_depth(depth)
    _check_K_for(depth, K)
    d_th = check_positive(d_th, "d_th")
    if backend not in ("auto", "opencv", "scipy", "torch"):
        raise ValueError(f"backend must be 'auto', 'opencv', 'scipy' or 'torch', got {backend!r}")
    if backend == "auto":
        backend = "opencv"
    B, _, H, W = depth.shape
    G, valid, jh, jv = _speckle_joins(depth, K, d_th)
    if B * H * W == 0:
        backend = "torch"
    if backend == "torch":
        lab = _cc_torch(valid, jh, jv)
        n = B * H * W
        lab_c = torch.where(lab >= 0, lab, torch.full_like(lab, n))
        sizes = torch.bincount(lab_c.view(-1), minlength=n + 1)[:n]
        return lab, sizes, "torch"
    lab = _cc_opencv(G) if backend == "opencv" else _cc_scipy(G)
    lab = np.ascontiguousarray(lab)
    sizes = torch.bincount(torch.from_numpy(lab).view(-1)).numpy()  # faster than np.bincount on int32
    sizes[0] = 0  # background (invalid pixels)
    return lab, sizes, "numpy"


def speckle_filter(
    depth: Tensor, K: Tensor, d_th: float = 0.2, s_min: int = 50, backend: str = "auto"
) -> tuple[Tensor, Tensor]:
    """Speckle filter (the source's Algorithm 2): remove 4-connected regions (neighbours joined
    when their Euclidean 3-D distance is ``< d_th``) with fewer than ``s_min`` pixels.

    Args:
        depth: ``(B, 1, H, W)`` float, metres.
        K: ``(B, 3, 3)`` intrinsics.
        d_th: m, join distance (source optimum 0.2 m for a wall with sigma = 5 cm noise).
        s_min: pixels, smallest kept region (source setting 50 pixels; ``<= 1`` removes nothing).
        backend: connected-components backend, see :func:`speckle_labels`.

    Returns:
        ``(filtered_depth, removed)``, both ``(B, 1, H, W)``.
    """
    s_min = check_int(s_min, "s_min", minimum=0)
    check_depth(depth)
    _check_K_for(depth, K)
    B, _, H, W = depth.shape
    step = max(1, CHUNK_PIXELS // max(1, H * W))
    if B > step and depth.device.type == "cpu":
        # CPU frame chunks (see CHUNK_PIXELS); each chunk's mask is written straight into the
        # batch mask and the batch is zeroed in one pass (no concatenation of per-chunk results)
        removed = torch.empty((B, 1, H, W), dtype=torch.bool)
        for i in range(0, B, step):
            _speckle_removed(depth[i:i + step], K[i:i + step], d_th, s_min, backend, out=removed[i:i + step])
        return _apply(depth, removed), removed
    removed = _speckle_removed(depth, K, d_th, s_min, backend)
    return _apply(depth, removed), removed


def _speckle_removed(depth: Tensor, K: Tensor, d_th: float, s_min: int, backend: str,
                     out: Tensor | None = None) -> Tensor:
    """The speckle filter's ``(B,1,H,W)`` bool removal mask (written into ``out`` if given)."""
    lab, sizes, kind = _speckle_components(depth, K, d_th, backend)
    if kind == "numpy":
        small = sizes < s_min
        small[0] = False  # invalid pixels are not removed (they are 0 already)
        if out is not None and out.device.type == "cpu" and out.is_contiguous():
            np.take(small, lab, out=out.numpy()[:, 0], mode="clip")  # labels < len(small)
            return out
        removed = torch.from_numpy(np.take(small, lab)).to(depth.device)[:, None]
    else:
        removed = (lab >= 0) & (sizes[lab.clamp_min(0)] < s_min)
        removed = removed[:, None]
    if out is not None:
        out.copy_(removed)
        return out
    return removed


# --------------------------------------------------------------------------- statistical outlier
def mean_neighbor_distance(depth: Tensor, K: Tensor, k: int = 8) -> Tensor:
    """Mean 3-D distance to the ``k`` nearest valid pixels of the ordered neighbourhood (eq. 4.18).

    The neighbourhood is the smallest square window with at least ``k`` neighbours
    (``k <= 8``: 3x3, ``<= 24``: 5x5, ...); among its valid pixels the ``k`` nearest are averaged
    (fewer if fewer are valid). Returns ``(B, 1, H, W)`` metres; ``inf`` for a valid pixel with no
    valid neighbour, ``0`` where invalid.
    """
    check_depth(depth)
    _check_K_for(depth, K)
    k = check_int(k, "k", minimum=1)
    r = 1
    while (2 * r + 1) ** 2 - 1 < k:
        r += 1
    B, _, H, W = depth.shape
    z = depth.detach()
    valid = z > 0
    nrm, pairs = _ray_geometry(K, H, W, r, z.dtype)
    rng = z * nrm
    offs = list(pairs)
    M = 2 * len(offs)
    D = torch.full((B, M, H, W), float("inf"), dtype=z.dtype, device=z.device)
    for i, off in enumerate(offs):
        a, b = _pair_slices(*off, H, W)
        ra, rb, e2 = _pair_terms(rng, pairs[off][1], a, b)
        both = valid[:, :, a[0], a[1]] & valid[:, :, b[0], b[1]]
        dist = torch.where(both, e2.clamp_min(0).sqrt(), torch.full_like(e2, float("inf")))
        D[:, i:i + 1, a[0], a[1]] = dist  # p -> q at offset +off
        D[:, len(offs) + i:len(offs) + i + 1, b[0], b[1]] = dist  # q -> p at offset -off
    if k < M:
        D = torch.topk(D, k, dim=1, largest=False, sorted=False).values
    fin = torch.isfinite(D)
    cnt = fin.sum(1, keepdim=True)
    zero = torch.zeros((), dtype=D.dtype, device=D.device)
    mean = torch.where(fin, D, zero).sum(1, keepdim=True) / cnt.clamp_min(1)
    mean = torch.where(cnt > 0, mean, torch.full_like(mean, float("inf")))
    return torch.where(valid, mean, zero)


def statistical_outlier_filter(
    depth: Tensor, K: Tensor, k: int = 8, std_ratio: float = 1.0, d_th: float | None = None
) -> tuple[Tensor, Tensor]:
    """Statistical outlier filter (baseline, eq. 4.18-4.19) on the ordered pixel neighbourhood.

    ``d(p)`` is the mean distance to the ``k`` nearest valid neighbours in the pixel window
    (:func:`mean_neighbor_distance`). A valid pixel is removed if

    * ``d_th is None`` (default, PCL/Open3D style): ``d(p) > mean + std_ratio * std``, with mean
      and std of ``d`` over the frame's valid pixels (global per frame);
    * ``d_th`` given (the source's eq. 4.19): ``d(p) > d_th`` metres (source optimum 0.2 m).

    Valid pixels without any valid neighbour are always removed.

    Args:
        depth: ``(B, 1, H, W)`` float, metres.
        K: ``(B, 3, 3)`` intrinsics.
        k: number of nearest neighbours (default 8 = the 3x3 window).
        std_ratio: multiples of the per-frame std above the mean (used when ``d_th`` is None).
        d_th: m, absolute threshold of eq. 4.19 (replaces the statistical rule when given).

    Returns:
        ``(filtered_depth, removed)``, both ``(B, 1, H, W)``.
    """
    std_ratio = float(std_ratio)
    if not math.isfinite(std_ratio):
        raise ValueError(f"std_ratio must be finite, got {std_ratio}")
    if d_th is not None:
        d_th = check_positive(d_th, "d_th")
    check_depth(depth)
    _check_K_for(depth, K)
    res = _chunked(lambda x, kk: statistical_outlier_filter(x, kk, k=k, std_ratio=std_ratio, d_th=d_th), depth, K)
    if res is not None:
        return res
    d = mean_neighbor_distance(depth, K, k=k)
    valid = depth.detach() > 0
    fin = valid & torch.isfinite(d)
    if d_th is not None:
        removed = valid & ~(d <= d_th)
    else:
        dz = torch.where(fin, d, torch.zeros((), dtype=d.dtype, device=d.device))
        n = fin.sum((1, 2, 3), keepdim=True).clamp_min(1).to(d.dtype)
        mu = dz.sum((1, 2, 3), keepdim=True) / n
        var = (torch.where(fin, d - mu, torch.zeros((), dtype=d.dtype, device=d.device)) ** 2).sum(
            (1, 2, 3), keepdim=True
        ) / (n - 1).clamp_min(1)
        thr = mu + std_ratio * var.sqrt()
        removed = valid & ~(d <= thr)
    return _apply(depth, removed), removed


# --------------------------------------------------------------------------- cascade
#: Filter short names -> functions (the names used in cascades and overrides).
FILTERS: dict[str, Any] = {
    "passthrough": passthrough_filter,
    "amplitude": amplitude_filter,
    "jump_edge": jump_edge_filter,
    "speckle": speckle_filter,
    "statistical_outlier": statistical_outlier_filter,
}

#: Named cascades: ToF = jump edge -> amplitude -> speckle (6.3.3); structured light =
#: passthrough 5 m (7.x: "no filtering needed, but a passthrough filter at 5 m").
CASCADES: dict[str, list[tuple[str, dict]]] = {
    "tof": [("jump_edge", {}), ("amplitude", {}), ("speckle", {})],
    "structured_light": [("passthrough", {})],
    "none": [],
}


def _canon(name: str) -> str:
    if not isinstance(name, str):
        raise TypeError(f"filter name must be a str, got {type(name).__name__}")
    n = name.lower().strip()
    if n.endswith("_filter"):
        n = n[: -len("_filter")]
    n = {"jumpedge": "jump_edge", "sor": "statistical_outlier", "statistical": "statistical_outlier"}.get(n, n)
    if n not in FILTERS:
        raise ValueError(f"unknown filter {name!r}; choose from {sorted(FILTERS)}")
    return n


def _resolve_cascade(cascade: Any, has_amplitude: bool) -> tuple[list[tuple[str, dict]], bool]:
    """-> (steps, named). ``named`` True for a preset name (amplitude then optional)."""
    if isinstance(cascade, str):
        c = cascade.lower()
        if c == "auto":
            c = "tof" if has_amplitude else "structured_light"
        if c not in CASCADES:
            raise ValueError(f"cascade must be 'auto', one of {sorted(CASCADES)} or a list of (name, kwargs), got {cascade!r}")
        return [(n, dict(kw)) for n, kw in CASCADES[c]], True
    if isinstance(cascade, Mapping) or not isinstance(cascade, Iterable):
        raise TypeError(f"cascade must be a str or a list of (name, kwargs), got {type(cascade).__name__}")
    steps = []
    for i, step in enumerate(cascade):
        if isinstance(step, str):
            name, kw = step, {}
        elif isinstance(step, Mapping):
            kw = dict(step)
            if "name" not in kw:
                raise ValueError(f"cascade[{i}] must have a 'name' key, got {sorted(kw)}")
            name = kw.pop("name")
        elif isinstance(step, Sequence) and len(step) == 2:
            name, kw = step[0], dict(step[1] or {})
        else:
            raise TypeError(f"cascade[{i}] must be a name, a (name, kwargs) pair or a mapping with 'name'")
        steps.append((_canon(name), kw))
    return steps, False


def filter_depth(
    frames,
    cascade: str | Sequence[Any] = "auto",
    *,
    passthrough: Mapping[str, Any] | None = None,
    amplitude: Mapping[str, Any] | None = None,
    jump_edge: Mapping[str, Any] | None = None,
    speckle: Mapping[str, Any] | None = None,
    statistical_outlier: Mapping[str, Any] | None = None,
):
    """Run a filter cascade on :class:`~env3d_torch.Frames` (SPEC 4.3, source 6.3.3).

    Args:
        frames: a ``Frames`` batch (depth ``(B,1,H,W)``, ``K``, optional ``amplitude``).
        cascade: ``"auto"`` (``"tof"`` if the frames carry amplitude, else
            ``"structured_light"``), ``"tof"`` (jump edge -> amplitude -> speckle),
            ``"structured_light"`` (passthrough 5 m), ``"none"``, or a list of steps, each a
            filter name, a ``(name, kwargs)`` pair or a mapping ``{"name": ..., **kwargs}``.
            Names: ``passthrough``, ``amplitude``, ``jump_edge``, ``speckle``,
            ``statistical_outlier`` (a ``_filter`` suffix is accepted).
        passthrough, amplitude, jump_edge, speckle, statistical_outlier: per-filter keyword
            overrides, e.g. ``speckle={"d_th": 0.1}``; applied on top of the source defaults and
            of any kwargs in the cascade list, to every step of that filter. Overrides for filters
            not in the cascade are ignored.

    Amplitude: the preset cascades (``"tof"``/``"auto"``) skip the amplitude step with a
    ``UserWarning`` when the frames carry no amplitude; an explicit list naming ``amplitude``
    raises ``ValueError`` instead.

    Returns:
        ``(filtered_frames, removed)``: new ``Frames`` (``frames.with_depth(...)``, ``valid``
        recomputed) and the ``(B, 1, H, W)`` bool union of the pixels removed by all steps.
    """
    from .frames import Frames

    if not isinstance(frames, Frames):
        raise TypeError(f"frames must be env3d_torch.Frames, got {type(frames).__name__}")
    overrides = {
        "passthrough": passthrough,
        "amplitude": amplitude,
        "jump_edge": jump_edge,
        "speckle": speckle,
        "statistical_outlier": statistical_outlier,
    }
    for key, ov in overrides.items():
        if ov is not None and not isinstance(ov, Mapping):
            raise TypeError(f"{key} must be a mapping of keyword overrides, got {type(ov).__name__}")
    has_amp = frames.amplitude is not None
    steps, named = _resolve_cascade(cascade, has_amp)
    depth = frames.depth
    removed = torch.zeros_like(frames.valid)
    for name, kw in steps:
        kw = {**kw, **dict(overrides[name] or {})}
        fn = FILTERS[name]
        if name == "amplitude":
            if not has_amp:
                if named:
                    warnings.warn("filter_depth: frames carry no amplitude; skipping the amplitude step", UserWarning)
                    continue
                raise ValueError("cascade names the amplitude filter but frames carry no amplitude")
            depth, rm = fn(depth, frames.amplitude, **kw)
        elif name == "passthrough":
            depth, rm = fn(depth, **kw)
        else:
            depth, rm = fn(depth, frames.K, **kw)
        removed = removed | rm
    return frames.with_depth(depth), removed


class DepthFilter(nn.Module):
    """Thin module holding a filter cascade; ``forward(frames) -> (frames, removed)``.

    Args:
        cascade: as in :func:`filter_depth`.
        **overrides: per-filter keyword dicts as in :func:`filter_depth`
            (``DepthFilter("tof", speckle={"d_th": 0.1})``).
    """

    def __init__(self, cascade: str | Sequence[Any] = "auto", **overrides: Mapping[str, Any] | None) -> None:
        super().__init__()
        for key in overrides:
            if _canon(key) != key:
                raise ValueError(f"unknown override {key!r}; use one of {sorted(FILTERS)}")
        self.cascade = cascade
        self.overrides = {k: (dict(v) if v is not None else None) for k, v in overrides.items()}

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> "DepthFilter":
        """From a ``configs/filters/*.yaml`` mapping (hydra/omegaconf ``DictConfig`` or dict)."""
        try:
            from omegaconf import OmegaConf

            if OmegaConf.is_config(cfg):
                cfg = OmegaConf.to_container(cfg, resolve=True)
        except ImportError:  # pragma: no cover
            pass
        cfg = dict(cfg)
        cascade = cfg.pop("cascade", "auto")
        return cls(cascade, **cfg)

    def forward(self, frames):
        return filter_depth(frames, self.cascade, **self.overrides)

    def extra_repr(self) -> str:
        return f"cascade={self.cascade!r}, overrides={self.overrides!r}"
