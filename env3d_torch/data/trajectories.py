"""Camera trajectories for synthetic sequences (camera-to-world poses, float64, 30 Hz by default)."""
from __future__ import annotations

import math
from typing import Any, Sequence

import torch
from torch import Tensor

from .._checks import check_int, check_positive
from .scene import _F64, look_at, rot_x, rot_y

__all__ = ["trajectory", "so3_exp", "TRAJECTORY_KINDS"]

TRAJECTORY_KINDS = ("pan_tilt", "orbit", "random_walk", "standstill")


def so3_exp(w: Tensor) -> Tensor:
    """Rodrigues: rotation vectors ``(..., 3)`` -> rotations ``(..., 3, 3)``."""
    th = w.norm(dim=-1, keepdim=True)[..., None]
    k = w / w.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    Kx = torch.zeros(*w.shape[:-1], 3, 3, dtype=w.dtype, device=w.device)
    Kx[..., 0, 1], Kx[..., 0, 2] = -k[..., 2], k[..., 1]
    Kx[..., 1, 0], Kx[..., 1, 2] = k[..., 2], -k[..., 0]
    Kx[..., 2, 0], Kx[..., 2, 1] = -k[..., 1], k[..., 0]
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(Kx)
    return eye + torch.sin(th) * Kx + (1 - torch.cos(th)) * (Kx @ Kx)


def _pose0(T0: Any) -> Tensor:
    if T0 is None:
        return torch.eye(4, dtype=_F64)
    T = torch.as_tensor(T0.detach().cpu() if isinstance(T0, Tensor) else T0, dtype=_F64)
    if T.shape != (4, 4):
        raise ValueError(f"T0 must have shape (4,4), got {tuple(T.shape)}")
    return T


def _motion_index(n: int, standstill_frames) -> list[int]:
    """Frame k -> index of the motion sample it shows; frames ``start..stop-1`` of each standstill
    segment repeat the pose of frame ``start``."""
    if standstill_frames is None:
        return list(range(n))
    segs = standstill_frames
    if len(segs) == 2 and all(isinstance(x, int) for x in segs):
        segs = [tuple(segs)]
    segs = [tuple(int(v) for v in s) for s in segs]
    for s in segs:
        if len(s) != 2 or not (0 <= s[0] < s[1] <= n):
            raise ValueError(f"standstill_frames entries must be (start, stop) with 0 <= start < stop <= n={n}, got {s}")
    m, out = 0, []
    for k in range(n):
        if k > 0 and not any(s < k < e for s, e in segs):
            m += 1
        out.append(m)
    return out


def trajectory(
    kind: str,
    n: int,
    rate_hz: float = 30.0,
    generator: torch.Generator | None = None,
    T0: Any = None,
    t0: float = 0.0,
    standstill_frames: Sequence | None = None,
    **kw,
) -> tuple[Tensor, Tensor]:
    """Camera trajectory of ``n`` poses sampled at ``rate_hz``.

    Kinds and their keyword arguments (radians, metres, seconds):

    * ``"pan_tilt"`` -- a head sweep at the position of ``T0``: ``pan(t) = pan_amp sin(2 pi t / pan_period)``
      about the world's gravity axis, ``tilt(t) = tilt0 + tilt_amp sin(2 pi t / tilt_period)`` about the
      camera x axis. Defaults ``pan_amp=0.4``, ``pan_period=12``, ``tilt_amp=0.15``, ``tilt_period=9``,
      ``tilt0=0``. Angular speed <= ``2 pi (pan_amp/pan_period + tilt_amp/tilt_period)``.
    * ``"orbit"`` -- around ``center=(0, 0.6, 1.5)`` at ``radius=1.0``, ``height=0.6`` above it
      (world up is -y), ``omega=0.15`` rad/s starting at ``phase0=0``, looking at the centre (``T0`` ignored).
    * ``"random_walk"`` -- smooth random linear and angular velocities (Ornstein-Uhlenbeck with
      correlation time ``tau=1.0`` s), norms clipped to ``max_speed=0.1`` m/s and ``max_rot=0.1`` rad/s
      (the source's ``d_max^t``, ``d_max^r``); starts at ``T0``.
    * ``"standstill"`` -- ``T0`` for every frame.

    Args:
        kind: one of ``TRAJECTORY_KINDS``.
        n: number of poses (>= 1).
        rate_hz: frame rate.
        generator: ``torch.Generator`` (random walk).
        T0: ``(4,4)`` start / base pose (default identity).
        t0: first timestamp (s).
        standstill_frames: ``(start, stop)`` or a list of them: frames ``start..stop-1`` repeat the pose
            of frame ``start`` (the motion resumes afterwards where it stopped).

    Returns:
        ``T_wc (n,4,4)`` float64 and ``timestamps (n,)`` float64 seconds (``t0 + k / rate_hz``).
    """
    if not isinstance(kind, str) or kind not in TRAJECTORY_KINDS:
        raise ValueError(f"kind must be one of {TRAJECTORY_KINDS}, got {kind!r}")
    n = check_int(n, "n", 1)
    rate_hz = check_positive(rate_hz, "rate_hz")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    dt = 1.0 / rate_hz
    Tb = _pose0(T0)
    midx = _motion_index(n, standstill_frames)
    nm = midx[-1] + 1
    times = torch.arange(nm, dtype=_F64) * dt

    def _take(kw_, name, default):
        v = kw_.pop(name, default)
        return float(v)

    if kind == "standstill":
        Tm = Tb.expand(nm, 4, 4).clone()
    elif kind == "pan_tilt":
        pa, pp = _take(kw, "pan_amp", 0.4), _take(kw, "pan_period", 12.0)
        ta, tp = _take(kw, "tilt_amp", 0.15), _take(kw, "tilt_period", 9.0)
        t00 = _take(kw, "tilt0", 0.0)
        check_positive(pp, "pan_period"); check_positive(tp, "tilt_period")
        Tm = torch.zeros(nm, 4, 4, dtype=_F64)
        for i, t in enumerate(times.tolist()):  # n small: a loop over poses, not pixels
            pan = pa * math.sin(2 * math.pi * t / pp)
            tilt = t00 + ta * math.sin(2 * math.pi * t / tp)
            Tm[i, :3, :3] = rot_y(pan) @ Tb[:3, :3] @ rot_x(tilt)  # pan about world gravity, tilt about camera x
            Tm[i, :3, 3] = Tb[:3, 3]
            Tm[i, 3, 3] = 1
    elif kind == "orbit":
        c = torch.as_tensor(kw.pop("center", (0.0, 0.6, 1.5)), dtype=_F64)
        rad, hgt = _take(kw, "radius", 1.0), _take(kw, "height", 0.6)
        om, ph = _take(kw, "omega", 0.15), _take(kw, "phase0", 0.0)
        check_positive(rad, "radius")
        Tm = torch.zeros(nm, 4, 4, dtype=_F64)
        for i, t in enumerate(times.tolist()):
            a = ph + om * t
            eye = c + torch.tensor([rad * math.sin(a), -hgt, -rad * math.cos(a)], dtype=_F64)
            Tm[i] = look_at(eye, c)
    else:  # random_walk
        vmax, wmax = _take(kw, "max_speed", 0.1), _take(kw, "max_rot", 0.1)
        tau = _take(kw, "tau", 1.0)
        check_positive(vmax, "max_speed", allow_zero=True); check_positive(wmax, "max_rot", allow_zero=True)
        check_positive(tau, "tau")
        a = math.exp(-dt / tau)
        xi = torch.randn((nm, 6), generator=generator, dtype=_F64)
        vel = torch.zeros(nm, 6, dtype=_F64)
        state = xi[0] * 0.5
        for i in range(nm):
            if i > 0:
                state = a * state + math.sqrt(1 - a * a) * xi[i]
            vel[i] = state
        v = vel[:, :3] * (vmax / 2)
        w = vel[:, 3:] * (wmax / 2)
        v = v * (vmax / v.norm(dim=1, keepdim=True).clamp_min(1e-300)).clamp(max=1.0)
        w = w * (wmax / w.norm(dim=1, keepdim=True).clamp_min(1e-300)).clamp(max=1.0)
        Tm = torch.zeros(nm, 4, 4, dtype=_F64)
        Tm[0] = Tb
        dR = so3_exp(w * dt)
        for i in range(1, nm):
            Tm[i, :3, :3] = Tm[i - 1, :3, :3] @ dR[i - 1]
            Tm[i, :3, 3] = Tm[i - 1, :3, 3] + v[i - 1] * dt
            Tm[i, 3, 3] = 1
    if kw:
        raise TypeError(f"trajectory({kind!r}) got unexpected keyword arguments {sorted(kw)}")
    T = Tm[torch.tensor(midx)]
    ts = float(t0) + torch.arange(n, dtype=_F64) * dt
    return T.contiguous(), ts
