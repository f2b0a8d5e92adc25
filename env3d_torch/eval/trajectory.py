"""Trajectory metrics: the source's error transform (SPEC 4.4, eqs. 6.23-6.31), TUM's relative pose
error (RPE, per frame pair or per second) and the absolute trajectory error (ATE) after Umeyama
alignment.

Poses are ``(N, 4, 4)`` camera-to-world ``T_wc`` (or relative transforms ``T_{k,k+1}`` that map frame
``k+1`` into frame ``k``, as registration returns ``T_ab``). NumPy and torch inputs are accepted;
torch inputs keep the autograd graph (float64 is recommended), NumPy inputs give NumPy outputs.
Everything is batched over poses (no Python loop over pairs).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "D_BAR", "error_transform", "e_trans", "e_rot", "rotation_angle", "e_rel", "e_abs",
    "relative_pose_error", "absolute_trajectory_error", "umeyama_alignment", "chain_relative",
    "RPEResult", "ATEResult", "evaluate_tum_files",
]

#: ``d_bar`` of (6.25): mean distance of the points from the rotation centre in the source's scenes (m).
D_BAR = 2.0


# ------------------------------------------------------------------------------------------ helpers
def _poses(x: Any, name: str, n: int | None = None) -> tuple[Tensor, bool]:
    """``(N,4,4)`` (or ``(4,4)``) NumPy / torch -> float tensor, and whether the input was NumPy."""
    is_np = not isinstance(x, Tensor)
    if is_np:
        try:
            x = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be a NumPy array or torch.Tensor of poses, got {type(x).__name__}") from None
    elif not x.is_floating_point():
        x = x.to(torch.float64)
    if x.dim() < 2 or x.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (N, 4, 4), got {tuple(x.shape)}")
    if n is not None and x.dim() != n:
        raise ValueError(f"{name} must have shape {'(N, 4, 4)' if n == 3 else '(4, 4)'}, got {tuple(x.shape)}")
    if not bool(torch.isfinite(x.detach()).all()):
        raise ValueError(f"{name} must be finite (got NaN or inf)")
    return x, is_np


def _out(x: Tensor, as_numpy: bool):
    return x.detach().cpu().numpy() if as_numpy else x


def _rigid_inv(T: Tensor) -> Tensor:
    R = T[..., :3, :3].transpose(-1, -2)
    t = -(R @ T[..., :3, 3:])
    top = torch.cat([R, t], -1)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom = bottom + torch.tensor([0, 0, 0, 1], dtype=T.dtype, device=T.device)
    return torch.cat([top, bottom], -2)


def _stats(x: Tensor) -> dict[str, float]:
    """mean / rmse / median / std / max / min of a 1-D tensor as floats (zeros when empty)."""
    x = x.detach().to(torch.float64)
    if x.numel() == 0:
        return dict(mean=0.0, rmse=0.0, median=0.0, std=0.0, max=0.0, min=0.0, n=0)
    return dict(mean=float(x.mean()), rmse=float(x.square().mean().sqrt()), median=float(x.median()),
                std=float(x.std(unbiased=False)), max=float(x.max()), min=float(x.min()), n=int(x.numel()))


# ------------------------------------------------------------------------- the source's metrics
def error_transform(T_g: Any, T_e: Any):
    """Error transform ``E = T_g^-1 T_e`` (6.23) for rigid ``(..., 4, 4)`` ground truth and estimate."""
    g, gn = _poses(T_g, "T_g")
    e, en = _poses(T_e, "T_e")
    g, e = torch.broadcast_tensors(g.to(torch.promote_types(g.dtype, e.dtype)), e.to(torch.promote_types(g.dtype, e.dtype)))
    return _out(_rigid_inv(g) @ e, gn and en)


def e_trans(E: Any):
    """Translational error ``||trans(E)||`` (6.24), metres, shape ``(...)``."""
    E, n = _poses(E, "E")
    return _out(torch.linalg.vector_norm(E[..., :3, 3], dim=-1), n)


def rotation_angle(R: Any):
    """Rotation angle ``arccos((trace(R) - 1) / 2)`` in radians of ``(..., 3, 3)`` rotations (or the
    rotation part of ``(..., 4, 4)``), computed as ``atan2(|axis part|, cos part)``: the same value,
    accurate near 0 and pi and differentiable away from the identity."""
    is_np = not isinstance(R, Tensor)
    R = torch.as_tensor(np.asarray(R, dtype=np.float64)) if is_np else R
    if R.shape[-2:] == (4, 4):
        R = R[..., :3, :3]
    if R.dim() < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    c = (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = torch.linalg.vector_norm(w, dim=-1) / 2
    return _out(torch.atan2(s, c), is_np)


def e_rot(E: Any, d_bar: float = D_BAR):
    """Rotational error ``d_bar * arccos((trace(rot(E)) - 1) / 2)`` (6.25), metres (arc length at
    ``d_bar`` metres from the rotation centre; the source uses ``d_bar = 2 m``)."""
    E, n = _poses(E, "E")
    if not (float(d_bar) > 0 and math.isfinite(float(d_bar))):
        raise ValueError(f"d_bar must be > 0 metres, got {d_bar}")
    return _out(float(d_bar) * rotation_angle(E), n)


def chain_relative(rel: Any, T0: Any = None):
    """Absolute poses from relative transforms: ``P_0 = T0`` (identity), ``P_{k+1} = P_k rel_k``.

    ``rel (N-1, 4, 4)`` -> ``(N, 4, 4)``. The chain is sequential by nature (one matmul per pose)."""
    r, n = _poses(rel, "rel", 3)
    P0 = torch.eye(4, dtype=r.dtype, device=r.device) if T0 is None else _poses(T0, "T0", 2)[0].to(r)
    out = [P0]
    for k in range(r.shape[0]):
        out.append(out[-1] @ r[k])
    return _out(torch.stack(out), n)


def _relatives(P: Tensor, i: Tensor, j: Tensor) -> Tensor:
    # index_select: torch's advanced indexing is orders of magnitude slower for small batches on CPU
    return _rigid_inv(P.index_select(0, i)) @ P.index_select(0, j)


def e_rel(Q: Any, P: Any, relative: bool = False, d_bar: float = D_BAR) -> dict:
    """Relative error per frame pair (6.26-6.28): ``E_rel,i = (Q_i^-1 Q_{i+1})^-1 (P_i^-1 P_{i+1})``.

    Args:
        Q: ground truth, ``(N, 4, 4)`` absolute poses, or ``(N-1, 4, 4)`` relative transforms
            ``T_{i,i+1}`` when ``relative``.
        P: estimate, same layout as ``Q``.
        relative: inputs are relative transforms.
        d_bar: metres, see :func:`e_rot`.

    Returns:
        dict ``E (n,4,4)``, ``e_t (n,)`` m, ``e_r (n,)`` m (d_bar-scaled), ``angle (n,)`` rad,
        ``e_t_mean``, ``e_r_mean`` (6.27, 6.28) and ``e = e_t_mean + e_r_mean`` (floats; 0 when n = 0).
    """
    q, qn = _poses(Q, "Q", 3)
    p, pn = _poses(P, "P", 3)
    if q.shape != p.shape:
        raise ValueError(f"Q and P must have the same shape, got {tuple(q.shape)} and {tuple(p.shape)}")
    dt = torch.promote_types(q.dtype, p.dtype)
    q, p = q.to(dt), p.to(dt)
    if not relative:
        idx = torch.arange(q.shape[0] - 1, device=q.device) if q.shape[0] > 1 else torch.zeros(0, dtype=torch.long)
        q, p = _relatives(q, idx, idx + 1), _relatives(p, idx, idx + 1)
    E = _rigid_inv(q) @ p
    et = torch.linalg.vector_norm(E[..., :3, 3], dim=-1)
    ang = rotation_angle(E)
    er = float(d_bar) * ang
    nn = qn and pn
    etm = float(et.detach().mean()) if et.numel() else 0.0
    erm = float(er.detach().mean()) if er.numel() else 0.0
    return dict(E=_out(E, nn), e_t=_out(et, nn), e_r=_out(er, nn), angle=_out(ang, nn),
                e_t_mean=etm, e_r_mean=erm, e=etm + erm, n=int(et.numel()))


def e_abs(Q: Any, P: Any, relative: bool = False, d_bar: float = D_BAR) -> dict:
    """Absolute error at the end of the trajectory (6.29-6.31): ``E_abs = T_g^-1 T^e`` with
    ``T_g = prod Q_i`` and ``T^e = prod P_i`` over the ``n`` relative transforms (for absolute poses:
    ``T_g = Q_0^-1 Q_n``, ``T^e = P_0^-1 P_n``).

    The ``1/n`` of (6.29) is read as a per-frame mean: ``e_t_per_frame = e_t / n`` and
    ``e_r_per_frame = e_r / n`` are given besides the end-point errors ``e_t`` (m) and ``e_r``
    (m, d_bar-scaled). Returns a dict with ``E (4,4)``, ``T_g``, ``T_e``, ``e_t``, ``e_r``, ``angle``
    (rad), ``e = e_t + e_r``, the per-frame values and ``n``; all zero for fewer than 2 poses.
    """
    q, qn = _poses(Q, "Q", 3)
    p, pn = _poses(P, "P", 3)
    if q.shape != p.shape:
        raise ValueError(f"Q and P must have the same shape, got {tuple(q.shape)} and {tuple(p.shape)}")
    dt = torch.promote_types(q.dtype, p.dtype)
    q, p = q.to(dt), p.to(dt)
    eye = torch.eye(4, dtype=dt, device=q.device)
    if relative:
        n = q.shape[0]
        Tg = torch.linalg.multi_dot([eye, eye, *q]) if n else eye
        Te = torch.linalg.multi_dot([eye, eye, *p]) if n else eye
    else:
        n = max(q.shape[0] - 1, 0)
        Tg = _rigid_inv(q[0]) @ q[-1] if n else eye
        Te = _rigid_inv(p[0]) @ p[-1] if n else eye
    E = _rigid_inv(Tg) @ Te
    et = torch.linalg.vector_norm(E[:3, 3])
    ang = rotation_angle(E)
    er = float(d_bar) * ang
    nn = qn and pn
    return dict(E=_out(E, nn), T_g=_out(Tg, nn), T_e=_out(Te, nn), e_t=_out(et, nn), e_r=_out(er, nn),
                angle=_out(ang, nn), e=_out(et + er, nn), e_t_per_frame=float(et.detach()) / n if n else 0.0,
                e_r_per_frame=float(er.detach()) / n if n else 0.0, n=n)


# ------------------------------------------------------------------------------- TUM RPE / ATE
@dataclass
class RPEResult:
    """Per-pair relative pose errors. ``pairs (P, 2)`` frame indices ``(i, j)``; ``trans (P,)`` m;
    ``rot (P,)`` rad; ``rot_deg (P,)``; ``dt (P,)`` s (or ``None`` without timestamps); ``E (P,4,4)``
    error transforms; ``summary``: mean / rmse / median / std / max / min of trans (m) and rot (deg)."""

    pairs: Any
    trans: Any
    rot: Any
    rot_deg: Any
    dt: Any
    E: Any
    summary: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.summary)


def _closest_index(ts: Tensor, targets: Tensor) -> Tensor:
    """Index of the stamp in sorted ``ts`` closest to each target (TUM ``find_closest_index``)."""
    n = ts.numel()
    j = torch.searchsorted(ts, targets)
    jl = (j - 1).clamp(0, n - 1)
    jr = j.clamp(0, n - 1)
    take_l = (targets - ts.index_select(0, jl)).abs() < (ts.index_select(0, jr) - targets).abs()
    return torch.where(take_l, jl, jr)


def relative_pose_error(
    gt_T_wc: Any,
    est: Any,
    timestamps: Any = None,
    delta: int = 1,
    per_second: bool = False,
    delta_seconds: float = 1.0,
    relative: bool | None = None,
) -> RPEResult:
    """Relative pose error between ground truth and an estimate.

    The error of a pair ``(i, j)`` is ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` (the source's 6.26 and the
    checks' convention); translational error ``||trans(E)||`` (m), rotational error the angle of
    ``rot(E)`` (rad and deg). TUM's ``evaluate_rpe.py`` uses ``(P_i^-1 P_j)^-1 (Q_i^-1 Q_j)``: the same
    rotation angle; its translation differs from ours by a term of the order (rotation error) x
    (relative translation of the pair).

    Args:
        gt_T_wc: ``(N, 4, 4)`` ground-truth camera-to-world poses (one per frame).
        est: ``(N, 4, 4)`` estimated ``T_wc``, or ``(N-1, 4, 4)`` relative transforms ``T_{k,k+1}``
            (frame ``k+1`` into frame ``k``), which are chained.
        timestamps: ``(N,)`` seconds (needed for ``per_second``; gives ``dt`` otherwise).
        delta: frame offset of the pairs ``(i, i + delta)``.
        per_second: TUM's "RPE per second": pairs ``(i, j)`` with ``j`` the frame whose stamp is
            closest to ``t_i + delta_seconds``; as in ``evaluate_rpe.py`` a pair whose ``j`` is the
            last frame is dropped.
        delta_seconds: seconds between the paired frames for ``per_second``.
        relative: force ``est`` to be read as absolute (False) or relative (True); ``None`` decides
            from its length (``N - 1`` -> relative).

    Returns:
        :class:`RPEResult` (NumPy arrays for NumPy input, tensors with graph for torch input).

    Raises:
        ValueError: shapes disagree, ``delta < 1``, ``per_second`` without timestamps.
    """
    g, gn = _poses(gt_T_wc, "gt_T_wc", 3)
    e, en = _poses(est, "est", 3)
    N = g.shape[0]
    if isinstance(delta, bool) or int(delta) != delta or delta < 1:
        raise ValueError(f"delta must be a positive int (frames), got {delta!r}")
    if relative is None:
        relative = e.shape[0] == N - 1 and N > 0
    if relative:
        if e.shape[0] != N - 1:
            raise ValueError(f"relative est must have N-1 = {N - 1} transforms, got {e.shape[0]}")
        e = chain_relative(e) if N > 0 else e
    elif e.shape[0] != N:
        raise ValueError(f"est must have N = {N} poses (or N-1 relative transforms), got {e.shape[0]}")
    dt = torch.promote_types(g.dtype, e.dtype)
    g, e = g.to(dt), e.to(dt)
    ts = None
    if timestamps is not None:
        ts = torch.as_tensor(np.asarray(timestamps.detach().cpu() if isinstance(timestamps, Tensor) else timestamps,
                                        dtype=np.float64)).reshape(-1)
        if ts.numel() != N:
            raise ValueError(f"timestamps has {ts.numel()} entries but gt_T_wc has {N} poses")
    if per_second:
        if ts is None:
            raise ValueError("per_second=True needs timestamps (seconds)")
        if not float(delta_seconds) > 0:
            raise ValueError(f"delta_seconds must be > 0, got {delta_seconds}")
        if not bool((ts[1:] >= ts[:-1]).all()):
            raise ValueError("timestamps must be sorted for per_second")
        i = torch.arange(N)
        j = _closest_index(ts, ts + float(delta_seconds)) if N else i
        keep = j != N - 1
        i, j = i[keep], j[keep]
    else:
        i = torch.arange(max(N - int(delta), 0))
        j = i + int(delta)
    i, j = i.to(g.device), j.to(g.device)
    E = _rigid_inv(_relatives(g, i, j)) @ _relatives(e, i, j)
    tr = torch.linalg.vector_norm(E[..., :3, 3], dim=-1)
    rot = rotation_angle(E)
    rot_deg = rot * (180.0 / math.pi)
    dts = (ts.index_select(0, j.cpu()) - ts.index_select(0, i.cpu())) if ts is not None else None
    nn = gn and en
    summ = {f"trans_{k}": v for k, v in _stats(tr).items() if k != "n"}
    summ.update({f"rot_deg_{k}": v for k, v in _stats(rot_deg).items() if k != "n"})
    summ["pairs"] = int(i.numel())
    pairs = torch.stack([i, j], 1) if i.numel() else torch.zeros(0, 2, dtype=torch.long)
    return RPEResult(
        pairs=pairs.cpu().numpy() if nn else pairs, trans=_out(tr, nn), rot=_out(rot, nn), rot_deg=_out(rot_deg, nn),
        dt=None if dts is None else (dts.numpy() if nn else dts), E=_out(E, nn), summary=summ,
    )


@dataclass
class ATEResult:
    """Absolute trajectory error. ``errors (N,)`` m per pose after alignment; ``rmse``, ``mean``,
    ``median``, ``std``, ``max``, ``min`` (m, floats); alignment ``R (3,3)``, ``t (3,)``, ``scale`` and
    ``T_align (4,4)`` such that ``gt ≈ scale * R @ est + t``."""

    errors: Any
    rmse: float
    mean: float
    median: float
    std: float
    max: float
    min: float
    R: Any
    t: Any
    scale: Any
    T_align: Any

    def as_dict(self) -> dict:
        return dict(rmse=self.rmse, mean=self.mean, median=self.median, std=self.std, max=self.max,
                    min=self.min, n=int(len(self.errors)), scale=float(self.scale))


def umeyama_alignment(src: Tensor, dst: Tensor, with_scale: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares similarity (Umeyama 1991) mapping ``src (N,3)`` onto ``dst (N,3)``:
    ``dst ≈ s R src + t``. Returns ``(R (3,3), t (3,), s)``; ``s = 1`` unless ``with_scale``."""
    n = src.shape[0]
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    Sigma = xd.T @ xs / n
    U, D, Vh = torch.linalg.svd(Sigma)
    S = torch.ones(3, dtype=src.dtype, device=src.device)
    if float(torch.linalg.det(U.detach()) * torch.linalg.det(Vh.detach())) < 0:
        S = torch.tensor([1.0, 1.0, -1.0], dtype=src.dtype, device=src.device)
    R = U @ torch.diag(S) @ Vh
    if with_scale:
        var_s = xs.square().sum() / n
        s = (D * S).sum() / var_s.clamp_min(torch.finfo(src.dtype).tiny)
    else:
        s = torch.ones((), dtype=src.dtype, device=src.device)
    t = mu_d - s * (R @ mu_s)
    return R, t, s


def absolute_trajectory_error(gt: Any, est: Any, with_scale: bool = False, align: str | None = "umeyama") -> ATEResult:
    """Absolute trajectory error of positions (TUM ``evaluate_ate.py``).

    Args:
        gt: ``(N, 4, 4)`` poses or ``(N, 3)`` positions (m), associated one to one with ``est``.
        est: same layout as ``gt``.
        with_scale: also fit a scale (monocular-style similarity alignment).
        align: ``"umeyama"`` (least-squares rigid / similarity alignment), ``"first"`` (map the first
            estimated pose onto the first ground-truth pose; needs poses) or ``None`` (no alignment).

    Returns:
        :class:`ATEResult` (NumPy for NumPy input; tensors keep the graph for torch input).
        Empty input gives zero statistics and an identity alignment.
    """
    is_np = not (isinstance(gt, Tensor) and isinstance(est, Tensor))

    def prep(x, name):
        x = torch.as_tensor(np.asarray(x, dtype=np.float64)) if not isinstance(x, Tensor) else x
        if not x.is_floating_point():
            x = x.to(torch.float64)
        if x.dim() == 3 and x.shape[1:] == (4, 4):
            return x[:, :3, 3], x
        if x.dim() == 2 and x.shape[1] == 3:
            return x, None
        raise ValueError(f"{name} must have shape (N, 4, 4) or (N, 3), got {tuple(x.shape)}")

    pg, Tg = prep(gt, "gt")
    pe, Te = prep(est, "est")
    if pg.shape != pe.shape:
        raise ValueError(f"gt and est must have the same number of poses, got {pg.shape[0]} and {pe.shape[0]}")
    if not (torch.isfinite(pg.detach()).all() and torch.isfinite(pe.detach()).all()):
        raise ValueError("gt and est must be finite")
    if align not in ("umeyama", "first", None):
        raise ValueError(f"align must be 'umeyama', 'first' or None, got {align!r}")
    dt = torch.promote_types(pg.dtype, pe.dtype)
    pg, pe = pg.to(dt), pe.to(dt)
    N = pg.shape[0]
    R = torch.eye(3, dtype=dt, device=pg.device)
    t = torch.zeros(3, dtype=dt, device=pg.device)
    s = torch.ones((), dtype=dt, device=pg.device)
    if N and align == "umeyama":
        if N == 1:
            t = pg[0] - pe[0]
        else:
            R, t, s = umeyama_alignment(pe, pg, with_scale)
    elif N and align == "first":
        if Tg is None or Te is None:
            raise ValueError("align='first' needs (N, 4, 4) poses for gt and est")
        A = Tg[0].to(dt) @ _rigid_inv(Te[0].to(dt))
        R, t = A[:3, :3], A[:3, 3]
    err = torch.linalg.vector_norm(pg - (s * (pe @ R.T) + t), dim=-1)
    st = _stats(err)
    Ta = torch.eye(4, dtype=dt, device=pg.device)
    Ta = torch.cat([torch.cat([s * R, t[:, None]], 1), Ta[3:]], 0)
    cv = (lambda x: x.detach().cpu().numpy()) if is_np else (lambda x: x)
    return ATEResult(errors=cv(err), rmse=st["rmse"], mean=st["mean"], median=st["median"], std=st["std"],
                     max=st["max"], min=st["min"], R=cv(R), t=cv(t), scale=cv(s), T_align=cv(Ta))


def evaluate_tum_files(gt_file: Any, est_file: Any, max_difference: float = 0.02, offset: float = 0.0,
                       with_scale: bool = False, d_bar: float = D_BAR) -> dict:
    """Score a TUM trajectory file against a ground-truth file, as TUM's tools do: stamps associated
    by :func:`~env3d_torch.data.tum.associate` (``|t_est - (t_gt + offset)| < max_difference`` s), then
    ATE (Umeyama, rigid unless ``with_scale``), RPE per frame pair and per second, and the source's
    ``e_rel`` / ``e_abs`` (``d_bar`` m). Returns a dict of floats (m, deg) with ``pairs`` (associated
    poses); ``ValueError`` when fewer than 2 poses associate."""
    from ..data.tum import associate, read_tum_trajectory

    gt_t, gt_T = read_tum_trajectory(gt_file)
    es_t, es_T = read_tum_trajectory(est_file)
    i, j = associate(es_t, gt_t, max_difference, offset)
    if len(i) < 2:
        raise ValueError(f"only {len(i)} poses of {est_file} associate with {gt_file} within {max_difference} s")
    ii, jj = torch.as_tensor(i), torch.as_tensor(j)
    E, G, ts = es_T.index_select(0, ii), gt_T.index_select(0, jj), es_t.index_select(0, ii)
    ate = absolute_trajectory_error(G, E, with_scale=with_scale)
    rpe = relative_pose_error(G, E, timestamps=ts)
    rps = relative_pose_error(G, E, timestamps=ts, per_second=True)
    er, ea = e_rel(G, E, d_bar=d_bar), e_abs(G, E, d_bar=d_bar)
    return dict(pairs=int(len(i)), ate_rmse=ate.rmse, ate_mean=ate.mean, ate_median=ate.median, ate_max=ate.max,
                rpe_trans_mean=rpe.summary["trans_mean"], rpe_trans_rmse=rpe.summary["trans_rmse"],
                rpe_rot_deg_mean=rpe.summary["rot_deg_mean"], rpe_per_second_trans_rmse=rps.summary["trans_rmse"],
                rpe_per_second_rot_deg_rmse=rps.summary["rot_deg_rmse"], rpe_per_second_pairs=rps.summary["pairs"],
                e_rel_t=er["e_t_mean"], e_rel_r=er["e_r_mean"], e_abs_t=float(ea["e_t"]), e_abs_r=float(ea["e_r"]))
