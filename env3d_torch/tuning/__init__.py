"""Threshold tuning from labelled scenes.

* :func:`run_tune` - ``env3d tune``: random search (``tune.method=random``) or the differentiable
  surrogate (``tune.method=surrogate``) over the GRG thresholds; writes ``DIR/best.yaml`` and
  ``DIR/trials.csv``.
* :func:`tune_surrogate`, :func:`scene_features`, :func:`soft_score` - the soft-threshold
  relaxation of the GRG decisions (:mod:`env3d_torch.tuning.surrogate`).
"""
from .surrogate import SURROGATE_KEYS, SceneFeatures, scene_features, soft_score, tune_surrogate
from .tune import labelled_scenes, run_tune, score_config

__all__ = ["run_tune", "labelled_scenes", "score_config", "tune_surrogate", "scene_features", "soft_score",
           "SceneFeatures", "SURROGATE_KEYS"]
