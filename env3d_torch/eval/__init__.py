"""Evaluation metrics: trajectories (source's error transform, TUM RPE / ATE), range-image
segmentation (Hoover et al. 1996) and classification (micro / macro recall, precision, F)."""
from .trajectory import (  # noqa: F401
    D_BAR, error_transform, e_trans, e_rot, rotation_angle, e_rel, e_abs, relative_pose_error,
    absolute_trajectory_error, umeyama_alignment, chain_relative, RPEResult, ATEResult, evaluate_tum_files,
)
from .segmentation import (  # noqa: F401
    overlap_matrix, hoover_compare, hoover_sweep, hoover_angle_error, region_adjacency, HOOVER_KEYS,
)
from .classification import confusion_matrix, classification_scores  # noqa: F401

__all__ = [
    "D_BAR", "error_transform", "e_trans", "e_rot", "rotation_angle", "e_rel", "e_abs", "relative_pose_error",
    "absolute_trajectory_error", "umeyama_alignment", "chain_relative", "RPEResult", "ATEResult", "evaluate_tum_files",
    "overlap_matrix", "hoover_compare", "hoover_sweep", "hoover_angle_error", "region_adjacency", "HOOVER_KEYS", "confusion_matrix", "classification_scores",
]
