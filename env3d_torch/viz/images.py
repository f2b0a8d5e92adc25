"""Label and normal images as uint8 RGB arrays (for PNG files and TensorBoard)."""
from __future__ import annotations

import numpy as np
import torch


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def label_image(labels, seed: int = 1) -> np.ndarray:
    """``labels (H, W)`` int (``-1`` = none) -> ``(H, W, 3)`` uint8 RGB, one seeded colour per id, black for ``-1``."""
    lab = _np(labels).astype(np.int64)
    rng = np.random.default_rng(seed)
    pal = rng.integers(40, 255, size=(max(int(lab.max(initial=0)) + 2, 2), 3), dtype=np.uint8)
    return np.where(lab[..., None] >= 0, pal[np.clip(lab, 0, None)], 0).astype(np.uint8)


def normal_image(normals) -> np.ndarray:
    """``normals (3, H, W)`` (towards the camera, 0 = undefined) -> ``(H, W, 3)`` uint8 RGB."""
    n = _np(normals)
    defined = np.abs(n).sum(0)[..., None] > 0
    return ((np.transpose(n, (1, 2, 0)) * -0.5 + 0.5) * 255 * defined).astype(np.uint8)
