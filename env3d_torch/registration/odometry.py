"""Frame-to-frame odometry: register all consecutive pairs in batches and chain poses in float64."""
from __future__ import annotations

import pathlib
from typing import Any

import torch
from torch import Tensor

from ..frames import Frames
from .rigid import RegistrationResult

__all__ = ["odometry", "chain_poses", "write_trajectory"]


def _slice(f: Frames, s: int, e: int) -> Frames:
    return Frames(depth=f.depth[s:e], K=f.K[s:e], valid=f.valid[s:e],
                  color=None if f.color is None else f.color[s:e],
                  amplitude=None if f.amplitude is None else f.amplitude[s:e],
                  pose_guess=None if f.pose_guess is None else f.pose_guess[s:e],
                  timestamps=None if f.timestamps is None else f.timestamps[s:e])


def chain_poses(T_rel: Tensor, T0: Tensor | None = None) -> Tensor:
    """``T_wc[k+1] = T_wc[k] @ T_rel[k]`` in float64.

    Args:
        T_rel: ``(N-1, 4, 4)`` relative transforms ``T_{k,k+1}`` (frame k+1 into frame k).
        T0: optional ``(4, 4)`` first pose (default identity).

    Returns:
        ``(N, 4, 4)`` float64 camera-to-world poses.
    """
    T_rel = T_rel.detach().to(torch.float64)
    T = torch.eye(4, dtype=torch.float64, device=T_rel.device) if T0 is None else T0.detach().to(torch.float64).to(T_rel.device)
    out = [T]
    for k in range(T_rel.shape[0]):  # a chain of 4x4 products (N small matrices), not per pixel
        T = T @ T_rel[k]
        out.append(T)
    return torch.stack(out)


def odometry(
    frames_or_sequence: Any,
    method: str = "icp",
    batch_size: int = 16,
    T0: Tensor | None = None,
    **register_kw: Any,
) -> tuple[Tensor, RegistrationResult]:
    """Register every consecutive frame pair and chain the poses.

    Args:
        frames_or_sequence: a :class:`Frames` batch of ``N`` frames (in time order), a list of them,
            or an object with ``.frames()`` returning one (e.g. :class:`env3d_torch.TumSequence`).
        method: registration method (see :func:`env3d_torch.registration.register`).
        batch_size: pairs registered at once (each batch shares its frames between pairs).
        T0: optional ``(4, 4)`` pose of the first frame (default identity).
        **register_kw: passed on to :func:`register`.

    Returns:
        ``T_wc (N, 4, 4)`` float64 camera-to-world poses and the :class:`RegistrationResult` of the
        ``N - 1`` pairs (empty for ``N = 1``).
    """
    from . import register

    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    fr = frames_or_sequence
    if not isinstance(fr, Frames):
        if hasattr(fr, "frames") and callable(fr.frames):
            fr = fr.frames()
        elif isinstance(fr, (list, tuple)) and fr and all(isinstance(f, Frames) for f in fr):
            fr = Frames(depth=torch.cat([f.depth for f in fr]), K=torch.cat([f.K for f in fr]),
                        valid=torch.cat([f.valid for f in fr]),
                        timestamps=None if any(f.timestamps is None for f in fr) else torch.cat([f.timestamps for f in fr]))
        else:
            raise TypeError(f"frames_or_sequence must be Frames, a list of Frames or a sequence with .frames(), "
                            f"got {type(frames_or_sequence).__name__}")
    N = fr.depth.shape[0]
    results = []
    for s in range(0, N - 1, batch_size):
        e = min(s + batch_size, N - 1)
        results.append(register(_slice(fr, s, e), _slice(fr, s + 1, e + 1), method=method, **register_kw))
    if results:
        res = RegistrationResult.cat(results)
    else:
        z = torch.zeros(0, dtype=torch.int64)
        res = RegistrationResult(T_ab=torch.zeros(0, 4, 4, dtype=fr.depth.dtype), n_info=z, n_corr=z, iterations=z,
                                 converged=z.bool(), degenerate=z.bool(), rmse=torch.zeros(0, dtype=fr.depth.dtype))
    return chain_poses(res.T_ab, T0), res


def write_trajectory(path: str | pathlib.Path, timestamps: Any, T_wc: Tensor) -> pathlib.Path:
    """TUM trajectory file (``timestamp tx ty tz qx qy qz qw``); uses
    :func:`env3d_torch.data.tum.write_tum_trajectory`."""
    from ..data.tum import write_tum_trajectory

    return write_tum_trajectory(path, timestamps, T_wc)
