"""Classification metrics of the source (SPEC 5, appendix A, after Manning et al. 2008).

The confusion matrix ``A`` has ground-truth classes in rows and predictions in columns: ``A_ij`` =
number of samples of true class ``i`` predicted as ``j``. Then

* ``R_mic = P_mic = F_mic = sum_i A_ii / sum_ij A_ij`` (A.1),
* ``R_mac = mean_i A_ii / sum_j A_ij`` (A.2), ``P_mac = mean_i A_ii / sum_j A_ji`` (A.3),
* ``F_mac = (1 + b^2) P_mac R_mac / (b^2 P_mac + R_mac)`` (A.4).

Classes absent from the data make a per-class ratio ``0/0``. With ``absent="skip"`` (default) such a
ratio is NaN in the per-class arrays and left out of its macro mean (recall is averaged over the
classes present in the ground truth, precision over the classes that were predicted); with
``absent="zero"`` it counts as 0 and the means run over every class present in the ground truth or
the prediction. Empty input gives 0 for every summary value, never NaN.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ._arrays import int_array

__all__ = ["confusion_matrix", "classification_scores"]


def _ints(x: Any, name: str) -> np.ndarray:
    return int_array(x, name, "integer class ids")


def confusion_matrix(gt: Any, pred: Any, n_classes: int | None = None, ignore: int | None = -1,
                     count_unassigned: bool = False) -> np.ndarray:
    """Confusion matrix ``A (n_classes, n_classes)`` int64, ``A[i, j]`` = samples of true class ``i``
    predicted as ``j``.

    Args:
        gt: class ids of any shape (e.g. ``(B, H, W)``), NumPy or torch; ``ignore`` = not labelled.
        pred: predicted class ids, same shape; ``ignore`` = nothing predicted.
        n_classes: number of classes (default: largest id + 1); ids must lie in ``[0, n_classes)``.
        ignore: id skipped in ``gt`` (and in ``pred``, see ``count_unassigned``); ``None``: none.
        count_unassigned: keep samples whose ``pred`` is ``ignore`` (and whose ``gt`` is labelled) in an
            extra last column, shape ``(n, n + 1)``, so that they lower recall (they are false negatives
            that no class predicted). Default: such samples are dropped.

    Raises:
        ValueError: shapes differ, ids out of range, bad ``n_classes``.  TypeError: non-integer ids.
    """
    g0 = _ints(gt, "gt")
    p0 = _ints(pred, "pred")
    if g0.shape != p0.shape:
        raise ValueError(f"gt and pred must have the same shape, got {g0.shape} and {p0.shape}")
    g, p = g0.reshape(-1), p0.reshape(-1)
    lab = np.ones(g.size, bool) if ignore is None else g != ignore
    assigned = np.ones(p.size, bool) if ignore is None else p != ignore
    if n_classes is None:
        vals = np.concatenate([g[lab], p[assigned]])
        n_classes = int(vals.max()) + 1 if vals.size else 0
    if isinstance(n_classes, bool) or int(n_classes) != n_classes or n_classes < 0:
        raise ValueError(f"n_classes must be a non-negative int, got {n_classes!r}")
    n = int(n_classes)
    for name, v, m in (("gt", g, lab), ("pred", p, assigned)):
        bad = m & ((v < 0) | (v >= n))
        if bad.any():
            raise ValueError(f"{name} has class ids outside [0, {n}) (e.g. {int(v[bad][0])}); set n_classes or ignore")
    both = lab & assigned
    A = np.bincount(g[both] * n + p[both], minlength=n * n).reshape(n, n) if n else np.zeros((0, 0), np.int64)
    if count_unassigned:
        un = np.bincount(g[lab & ~assigned], minlength=n)[:, None] if n else np.zeros((0, 1), np.int64)
        A = np.concatenate([A, un], 1)
    return A.astype(np.int64)


def classification_scores(conf: Any, beta: float = 1.0, absent: str = "skip") -> dict:
    """Micro / macro recall, precision and F-score of a confusion matrix (SPEC 5, eqs. A.1-A.4).

    Args:
        conf: ``(k, k)`` (or ``(k, k + 1)`` with an "unassigned" last column from
            :func:`confusion_matrix`) counts, rows = ground truth, columns = prediction.
        beta: weight of recall against precision in the F-score (1 = harmonic mean).
        absent: ``"skip"`` or ``"zero"``: how undefined ``0/0`` per-class ratios enter the macro means
            (see the module docstring).

    Returns:
        dict with floats ``R_mic, P_mic, F_mic, R_mac, P_mac, F_mac`` and ``F_mac_mean`` (mean of the
        per-class F), arrays ``R, P, F`` (per class, NaN where undefined with ``absent="skip"``),
        ``support`` (samples per true class), ``predicted`` (samples per predicted class), ``n``.
    """
    A = _ints(conf, "conf").astype(np.float64)
    if A.ndim != 2 or not (A.shape[1] == A.shape[0] or A.shape[1] == A.shape[0] + 1):
        raise ValueError(f"conf must have shape (k, k) or (k, k+1), got {A.shape}")
    if (A < 0).any():
        raise ValueError("conf must hold non-negative counts")
    if absent not in ("skip", "zero"):
        raise ValueError(f"absent must be 'skip' or 'zero', got {absent!r}")
    b2 = float(beta) ** 2
    if not b2 > 0:
        raise ValueError(f"beta must be non-zero, got {beta}")
    k = A.shape[0]
    diag = np.diag(A[:, :k]) if k else np.zeros(0)
    rows = A.sum(1)             # TP + FN (includes unassigned)
    cols = A[:, :k].sum(0)      # TP + FP
    total = A.sum()
    assigned_total = A[:, :k].sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        R = np.where(rows > 0, diag / np.where(rows > 0, rows, 1), np.nan)
        P = np.where(cols > 0, diag / np.where(cols > 0, cols, 1), np.nan)
    if absent == "zero":
        present = (rows > 0) | (cols > 0)
        R = np.where(present, np.nan_to_num(R, nan=0.0), np.nan)
        P = np.where(present, np.nan_to_num(P, nan=0.0), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        den = b2 * P + R
        F = np.where(np.isnan(P) | np.isnan(R), np.nan, np.where(den > 0, (1 + b2) * P * R / np.where(den > 0, den, 1), 0.0))

    def mean(x: np.ndarray) -> float:
        x = x[~np.isnan(x)]
        return float(x.mean()) if x.size else 0.0

    def fscore(p: float, r: float) -> float:
        d = b2 * p + r
        return float((1 + b2) * p * r / d) if d > 0 else 0.0

    R_mic = float(diag.sum() / total) if total > 0 else 0.0
    P_mic = float(diag.sum() / assigned_total) if assigned_total > 0 else 0.0
    R_mac, P_mac = mean(R), mean(P)
    return dict(
        R_mic=R_mic, P_mic=P_mic, F_mic=fscore(P_mic, R_mic), R_mac=R_mac, P_mac=P_mac, F_mac=fscore(P_mac, R_mac),
        F_mac_mean=mean(F), R=R, P=P, F=F, support=rows.astype(np.int64), predicted=cols.astype(np.int64), n=int(total),
    )
