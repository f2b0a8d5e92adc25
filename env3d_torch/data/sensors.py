"""Sensor models for synthetic depth: Kinect-like structured light and a time-of-flight camera.

Both are vectorised torch, seeded through ``torch.Generator`` and keep the input dtype/device.
"""
from __future__ import annotations

import functools
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from .scene import _vnorm
from .._checks import check_depth, check_float, check_int, check_K, check_positive, check_shape

__all__ = ["structured_light_noise", "tof_sensor", "KINECT_SIGMA_COEF"]

KINECT_SIGMA_COEF = 1.425e-3  # sigma(z) = 1.425e-3 * z^2 metres (Kinect depth noise model used by the source)


def _limit_threads(fn):
    """Run ``fn`` on ``num_threads`` torch CPU threads (keyword, default 1; ``None`` = unchanged),
    restoring the setting afterwards: on a shared CPU one thread is several times faster for these
    few-op image passes (see docs/results_synthetic.md)."""

    @functools.wraps(fn)
    def wrapper(*args, num_threads: int | None = 1, **kw):
        if num_threads is None:
            return fn(*args, **kw)
        num_threads = check_int(num_threads, "num_threads", 1)
        old = torch.get_num_threads()
        if old == num_threads:
            return fn(*args, **kw)
        torch.set_num_threads(num_threads)
        try:
            return fn(*args, **kw)
        finally:
            torch.set_num_threads(old)

    return wrapper


def _randn(shape, generator, dtype, device) -> Tensor:
    # draw on CPU when the generator lives there, so results do not depend on the device
    gdev = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, dtype=dtype, device=gdev).to(device)


def _rand(shape, generator, dtype, device) -> Tensor:
    gdev = generator.device if generator is not None else device
    return torch.rand(shape, generator=generator, dtype=dtype, device=gdev).to(device)


@_limit_threads
def structured_light_noise(
    depth: Tensor,
    generator: torch.Generator | None = None,
    sigma_scale: float = 1.0,
    quant: float = 5000.0,
    grazing_deg: float = 80.0,
    normals: Tensor | None = None,
    points: Tensor | None = None,
    K: Tensor | None = None,
    baseline: float | None = None,
    quant_mode: str = "depth",
    disparity_step: float = 0.125,
) -> Tensor:
    """Kinect-like structured-light depth.

    Model: ``z' = z + N(0, (sigma_scale * 1.425e-3 * z^2)^2)``, then quantisation, then holes.

    Args:
        depth: ``(B,1,H,W)`` exact depth in metres (``0`` = no return).
        generator: ``torch.Generator`` for reproducible noise.
        sigma_scale: multiplies ``sigma(z) = 1.425e-3 z^2`` m (``0`` = no Gaussian noise).
        quant: ``quant_mode="depth"``: round to ``1/quant`` m (TUM's 5000 units per metre; ``0`` = off).
        grazing_deg: pixels whose incidence angle (between the ray and the normal) exceeds this many
            degrees become holes (needs ``normals``; ``>= 90`` disables).
        normals: optional ``(B,3,H,W)`` camera-frame normals.
        points: optional ``(B,3,H,W)`` camera-frame points (else ``depth`` and ``K`` give them).
        K: ``(B,3,3)`` intrinsics; needed for shadows, disparity quantisation and grazing holes
            without ``points``.
        baseline: projector offset along camera +x in metres (Kinect 0.075); when given, pixels the
            projector cannot see (shadows) become ``0``; ``None`` = no shadows.
        quant_mode: ``"depth"`` (round to ``1/quant`` m) or ``"disparity"`` (Kinect-like: round the
            disparity ``fx * b / z`` to ``disparity_step`` pixels; needs ``K``; uses ``baseline`` or 0.075 m).
        disparity_step: disparity quantisation step in pixels (Kinect: 1/8).
        num_threads: torch CPU threads used (keyword only, default 1, restored afterwards; ``None``
            leaves the setting alone).

    Returns:
        ``(B,1,H,W)`` noisy depth (same dtype/device), ``0`` where no return.
    """
    check_depth(depth)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    check_positive(sigma_scale, "sigma_scale", allow_zero=True)
    check_positive(quant, "quant", allow_zero=True)
    check_positive(grazing_deg, "grazing_deg")
    if quant_mode not in ("depth", "disparity"):
        raise ValueError(f"quant_mode must be 'depth' or 'disparity', got {quant_mode!r}")
    B, _, H, W = depth.shape
    if K is not None:
        check_K(K, batch=B)
        K = K.to(depth.dtype)
    if baseline is not None:
        check_positive(baseline, "baseline")
        if K is None:
            raise ValueError("K is required for shadows (baseline given)")
    if normals is not None:
        check_float(normals, "normals")
        check_shape(normals, "normals", (B, 3, H, W))
    if points is not None:
        check_float(points, "points")
        check_shape(points, "points", (B, 3, H, W))
    valid = depth > 0
    z = depth
    # holes at grazing angles
    hole = torch.zeros_like(valid)
    if normals is not None and grazing_deg < 90:
        if points is None:
            if K is None:
                raise ValueError("K or points is required for grazing-angle holes")
            from ..camera import unproject_depth

            points = unproject_depth(depth, K)
        p = points.to(depth.dtype)
        cosi = -(normals.to(depth.dtype) * p).sum(1, keepdim=True) / _vnorm(p, 1, True).clamp_min(1e-12)
        hole |= cosi.abs() < math.cos(math.radians(grazing_deg))
    # projector shadows: a pixel is lit iff no pixel to its right in the row maps to a smaller projector column
    if baseline is not None:
        fx = K[:, 0, 0].view(B, 1, 1, 1)
        u = torch.arange(W, dtype=depth.dtype, device=depth.device).view(1, 1, 1, W)
        up = torch.where(valid, u - fx * baseline / z.clamp_min(1e-12), torch.full_like(z, math.inf))
        rev = torch.flip(up, dims=[3])
        cm = torch.cummin(rev, dim=3).values
        # min over strictly-right pixels: shift by one
        cm = torch.cat([torch.full_like(cm[..., :1], math.inf), cm[..., :-1]], dim=3)
        right_min = torch.flip(cm, dims=[3])
        hole |= valid & (right_min < up - 1e-9)
    zn = z
    if sigma_scale > 0:
        zn = z + _randn(z.shape, generator, z.dtype, z.device) * (sigma_scale * KINECT_SIGMA_COEF) * z * z
    if quant_mode == "depth":
        if quant > 0:
            zn = torch.round(zn * quant) / quant
    else:
        if K is None:
            raise ValueError("K is required for quant_mode='disparity'")
        b = baseline if baseline is not None else 0.075
        fb = K[:, 0, 0].view(B, 1, 1, 1) * b
        disp = fb / zn.clamp_min(1e-6)
        disp = torch.round(disp / disparity_step).clamp_min(1) * disparity_step
        zn = fb / disp
    keep = valid & ~hole & (zn > 0)
    return torch.where(keep, zn, torch.zeros_like(zn))


@_limit_threads
def tof_sensor(
    rendered: Any,
    generator: torch.Generator | None = None,
    sigma: float = 0.01,
    unambiguous_range: float = 7.5,
    amplitude_ref: float = 1.0,
    flying: bool = True,
    jump_th: float = 0.1,
    flying_prob: float = 1.0,
    low_amplitude: float = 0.01,
    sigma_max_scale: float = 10.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Time-of-flight camera model on an exact :class:`~env3d_torch.data.scene.Rendered` view.

    * amplitude ``A = amplitude_ref * reflectivity * |cos(incidence)| / r^2`` (``r`` range in m);
    * range noise ``N(0, s^2)`` with ``s = sigma * min(sqrt(amplitude_ref / A), sigma_max_scale)``
      (``sigma`` at 1 m, head-on, reflectivity 1): low-amplitude pixels are noisier;
    * pixels with ``A < low_amplitude`` return a uniformly random range in ``(0, unambiguous_range)``
      (amplitude noise);
    * phase wrap: ranges beyond ``unambiguous_range`` are measured modulo it;
    * flying pixels: a pixel next to a depth jump larger than ``jump_th`` m (4-neighbourhood) becomes,
      with probability ``flying_prob``, a mix ``w z_fg + (1-w) z_bg`` with ``w ~ U(0.1, 0.9)``.

    Args:
        rendered: a ``Rendered`` (needs ``depth``, ``points``, ``normals``, ``reflectivity``).
        generator: ``torch.Generator`` for reproducible noise.
        num_threads: torch CPU threads used (keyword only, default 1, restored afterwards).

    Returns:
        ``depth (B,1,H,W)`` metres (``0`` no return), ``amplitude (B,1,H,W)`` and ``noise_mask (B,1,H,W)``
        bool: pixels whose value is injected noise (flying, wrapped or amplitude noise), not the
        surface plus Gaussian noise.
    """
    for name in ("depth", "points", "normals"):
        if not hasattr(rendered, name):
            raise TypeError(f"rendered must be a Rendered (from render()), got {type(rendered).__name__}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    check_positive(sigma, "sigma", allow_zero=True)
    check_positive(unambiguous_range, "unambiguous_range")
    check_positive(amplitude_ref, "amplitude_ref")
    check_positive(jump_th, "jump_th")
    check_positive(low_amplitude, "low_amplitude", allow_zero=True)
    check_positive(sigma_max_scale, "sigma_max_scale")
    if not 0 <= float(flying_prob) <= 1:
        raise ValueError(f"flying_prob must be in [0, 1], got {flying_prob}")
    z = rendered.depth
    check_depth(z, "rendered.depth")
    dt, dev = z.dtype, z.device
    B, _, H, W = z.shape
    valid = z > 0
    p = rendered.points.to(dt)
    n = rendered.normals.to(dt)
    rng_ = _vnorm(p, 1, True)  # range along the ray
    scale = torch.where(valid, rng_ / z.clamp_min(1e-12), torch.ones_like(z))  # range per unit depth
    refl = rendered.reflectivity if getattr(rendered, "reflectivity", None) is not None else valid.to(dt)
    cosi = (-(n * p).sum(1, keepdim=True) / rng_.clamp_min(1e-12)).abs()
    amp = torch.where(valid, amplitude_ref * refl.to(dt) * cosi / (rng_ * rng_).clamp_min(1e-12), torch.zeros_like(z))

    noise_mask = torch.zeros_like(valid)
    r_meas = rng_.clone()
    # flying pixels at depth jumps
    if flying and flying_prob > 0:
        zp = F.pad(z, (1, 1, 1, 1), value=0.0)
        best_gap = torch.zeros_like(z)
        nb_depth = torch.zeros_like(z)
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nb = zp[:, :, 1 + dy: 1 + dy + H, 1 + dx: 1 + dx + W]
            gap = torch.where((nb > 0) & valid, (nb - z).abs(), torch.zeros_like(z))
            better = gap > best_gap
            best_gap = torch.where(better, gap, best_gap)
            nb_depth = torch.where(better, nb, nb_depth)
        cand = valid & (best_gap > jump_th)
        pick = _rand(z.shape, generator, dt, dev) < flying_prob
        w = 0.1 + 0.8 * _rand(z.shape, generator, dt, dev)
        fly = cand & pick
        z_mix = w * z + (1 - w) * nb_depth
        r_meas = torch.where(fly, z_mix * scale, r_meas)
        noise_mask |= fly
    # Gaussian range noise, larger at low amplitude
    if sigma > 0:
        s = sigma * torch.sqrt(amplitude_ref / amp.clamp_min(1e-12)).clamp(max=sigma_max_scale)
        r_meas = r_meas + _randn(z.shape, generator, dt, dev) * s
    # amplitude noise: random range
    if low_amplitude > 0:
        low = valid & (amp < low_amplitude)
        r_rand = _rand(z.shape, generator, dt, dev) * unambiguous_range
        r_meas = torch.where(low, r_rand, r_meas)
        noise_mask |= low
    # phase wrap-around
    wrapped = valid & (r_meas >= unambiguous_range)
    r_meas = torch.where(wrapped, torch.remainder(r_meas, unambiguous_range), r_meas)
    noise_mask |= wrapped
    depth = torch.where(valid & (r_meas > 0), r_meas / scale, torch.zeros_like(z))
    return depth, amp, noise_mask & valid
