"""Registration of consecutive depth frames: FRIR (the source's method), projective point-to-plane
ICP, their combination, the weighted rigid fit, and odometry over sequences.

Entry point: :func:`register` (``T_ab`` maps points of frame b into frame a).
"""
from __future__ import annotations

import inspect
from typing import Any

import torch

from .._threads import torch_threads
from torch import Tensor

from ..frames import Frames
from .rigid import RegistrationResult, rigid_fit, se3_exp, so3_exp, pose_delta
from .icp import icp_register
from .frir import frir_register, information_points

__all__ = ["register", "RegistrationResult", "rigid_fit", "icp_register", "frir_register", "information_points",
           "odometry", "chain_poses", "write_trajectory", "se3_exp", "so3_exp", "pose_delta"]

METHODS = ("frir", "icp", "frir+icp")


_threads = torch_threads  # shared context manager (env3d_torch/_threads.py)


def _check_pair(frames_a: Any, frames_b: Any) -> None:
    for name, f in (("frames_a", frames_a), ("frames_b", frames_b)):
        if not isinstance(f, Frames):
            raise TypeError(f"{name} must be env3d_torch.Frames, got {type(f).__name__}")
    if frames_a.depth.shape[0] != frames_b.depth.shape[0]:
        raise ValueError(f"frames_a and frames_b must have the same batch size, got {frames_a.depth.shape[0]} and {frames_b.depth.shape[0]}")
    if frames_a.depth.shape[-2:] != frames_b.depth.shape[-2:]:
        raise ValueError(f"frames_a and frames_b must have the same image size, got {tuple(frames_a.depth.shape[-2:])} and {tuple(frames_b.depth.shape[-2:])}")
    if frames_a.depth.dtype != frames_b.depth.dtype:
        raise TypeError(f"frames_a and frames_b must have the same dtype, got {frames_a.depth.dtype} and {frames_b.depth.dtype}")
    Ka, Kb = frames_a.K, frames_b.K.to(frames_a.K.dtype)
    if not torch.allclose(Ka, Kb, rtol=1e-5, atol=1e-6):
        raise ValueError("frames_a and frames_b must have the same intrinsics K (one camera)")


def _check_init(init: Any, B: int, like: Tensor) -> Tensor | None:
    if init is None:
        return None
    if not isinstance(init, Tensor):
        raise TypeError(f"init must be a torch.Tensor (B,4,4) or None, got {type(init).__name__}")
    if init.dim() == 2 and tuple(init.shape) == (4, 4):
        init = init.expand(B, 4, 4)
    if tuple(init.shape) != (B, 4, 4):
        raise ValueError(f"init must have shape ({B}, 4, 4), got {tuple(init.shape)}")
    if not torch.isfinite(init).all():
        raise ValueError("init must be finite")
    return init.to(dtype=like.dtype, device=like.device)


def register(
    frames_a: Frames,
    frames_b: Frames,
    method: str = "icp",
    init: Tensor | None = None,
    *,
    threads: int | None = 1,
    frir: dict | None = None,
    icp: dict | None = None,
    still_t: float = 5e-4,
    still_r: float = 3.5e-4,
    **overrides: Any,
) -> RegistrationResult:
    """Register each current frame of ``frames_b`` against the previous frame of ``frames_a``.

    Args:
        frames_a: ``B`` previous frames (targets).
        frames_b: ``B`` current frames (sources), same size and intrinsics.
        method: ``"icp"`` (default: projective point-to-plane ICP, the winner on TUM fr1_rpy, see
            ``docs/results_registration.md``), ``"frir"`` (the source's FRIR) or ``"frir+icp"``
            (FRIR result seeds ICP; FRIR's implicit standstill detection is kept, see ``still_t``).
        init: optional ``(B, 4, 4)`` (or ``(4, 4)``) initial ``T_ab``. Without one, and when both
            batches carry ``pose_guess`` (camera to world), ``init = pose_a^-1 pose_b``.
        threads: torch intra-op threads while registering (1 is fastest on a shared/busy CPU;
            ``None`` keeps the global setting).
        frir, icp: keyword overrides for the two stages of ``"frir+icp"``.
        still_t, still_r: ``"frir+icp"`` keeps the FRIR result (standstill) where FRIR finds
            (almost) no information points and ICP moved less than ``still_t`` metres and
            ``still_r`` radians (defaults 0.5 mm, 0.02 deg: below the sensor noise).
        **overrides: keyword arguments of :func:`frir_register` / :func:`icp_register` for the
            single-stage methods (defaults in ``configs/registration/{frir,icp}.yaml``).

    Returns:
        :class:`RegistrationResult` with ``T_ab (B,4,4)`` mapping points of frame b into frame a.
    """
    _check_pair(frames_a, frames_b)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be a positive int or None, got {threads!r}")
    B = frames_a.depth.shape[0]
    da, db, K = frames_a.depth, frames_b.depth, frames_a.K.to(frames_a.depth.dtype)
    init = _check_init(init, B, da)
    if init is None and frames_a.pose_guess is not None and frames_b.pose_guess is not None:
        from ..camera import invert_pose

        init = (invert_pose(frames_a.pose_guess.double()) @ frames_b.pose_guess.double()).to(da.dtype)
    with _threads(threads):
        if method == "icp":
            return icp_register(da, db, K, init, **overrides)
        if method == "frir":
            return frir_register(da, db, K, init, **overrides)
        if overrides:
            raise TypeError(f"method 'frir+icp' takes stage overrides as frir={{...}}, icp={{...}}; got {sorted(overrides)}")
        fkw = dict(frir or {})
        r1 = frir_register(da, db, K, init, **fkw)
        r2 = icp_register(da, db, K, r1.T_ab, **(icp or {}))
        # FRIR's implicit standstill detection: (almost) no information points -> keep its result
        # ... but only where ICP agrees that the motion is below the noise level (slow motion
        # also gives few differential points)
        min_info = fkw.get("min_info", inspect.signature(frir_register).parameters["min_info"].default)
        ang, tn = pose_delta(r1.T_ab, r2.T_ab)
        still = (r1.n_info < 2 * min_info) & (ang < still_r) & (tn < still_t)
        pick = lambda x1, x2: torch.where(still.reshape(-1, *([1] * (x1.dim() - 1))), x1, x2)  # noqa: E731
        return RegistrationResult(T_ab=pick(r1.T_ab, r2.T_ab), n_info=r1.n_info, n_corr=pick(r1.n_corr, r2.n_corr),
                                  iterations=r1.iterations + torch.where(still, torch.zeros_like(r2.iterations), r2.iterations),
                                  converged=pick(r1.converged, r2.converged), degenerate=pick(r1.degenerate, r2.degenerate),
                                  rmse=pick(r1.rmse, r2.rmse))


from .odometry import odometry, chain_poses, write_trajectory  # noqa: E402
