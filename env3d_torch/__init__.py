"""env3d-torch: batched PyTorch depth-frame pipeline for hybrid 3-D environment models.

Documented entry points: :class:`Frames`, :func:`unproject`, :func:`project`, the synthetic
renderer (:mod:`env3d_torch.data.synthetic`), :class:`TumSequence`, :mod:`env3d_torch.eval`.
"""
from .types import SurfaceClass, Segment, SegmentationResult
from .frames import Frames
from .camera import (
    pixel_rays, unproject, unproject_depth, project, transform_points, pose_to_tum, tum_to_pose,
    quat_to_rotmat, rotmat_to_quat, invert_pose,
)
from .data.io import data_root
# eager: the function `normals` shadows its submodule of the same name (import env3d_torch.normals
# still gives the module through sys.modules)
from .normals import normals, normals_nnb, normals_integral, normals_pca

__version__ = "0.1.0"

__all__ = [
    "SurfaceClass", "Segment", "SegmentationResult", "Frames", "pixel_rays", "unproject", "unproject_depth", "project", "transform_points",
    "pose_to_tum", "tum_to_pose", "quat_to_rotmat", "rotmat_to_quat", "invert_pose", "data_root",
]

# Later stages register themselves here as they land (lazy, so a missing optional stage never
# breaks `import env3d_torch`).
_LAZY = {
    "TumSequence": ("env3d_torch.data.tum", "TumSequence"),
    "classify_points": ("env3d_torch.features", "classify_points"),
    "principal_curvatures": ("env3d_torch.features", "principal_curvatures"),
    "rsd": ("env3d_torch.features", "rsd"),
    "fpfh": ("env3d_torch.features", "fpfh"),
    "ordered_neighbors": ("env3d_torch.neighborhood", "ordered_neighbors"),
    "search_mask": ("env3d_torch.neighborhood", "search_mask"),
    "filter_depth": ("env3d_torch.filters", "filter_depth"),
    "DepthFilter": ("env3d_torch.filters", "DepthFilter"),
    "speckle_filter": ("env3d_torch.filters", "speckle_filter"),
    "jump_edge_filter": ("env3d_torch.filters", "jump_edge_filter"),
    "amplitude_filter": ("env3d_torch.filters", "amplitude_filter"),
    "passthrough_filter": ("env3d_torch.filters", "passthrough_filter"),
    "statistical_outlier_filter": ("env3d_torch.filters", "statistical_outlier_filter"),
    "register": ("env3d_torch.registration", "register"),
    "odometry": ("env3d_torch.registration", "odometry"),
    "RegistrationResult": ("env3d_torch.registration", "RegistrationResult"),
    "rigid_fit": ("env3d_torch.registration", "rigid_fit"),
    "icp_register": ("env3d_torch.registration", "icp_register"),
    "frir_register": ("env3d_torch.registration", "frir_register"),
    "segment": ("env3d_torch.segmentation", "segment"),
    "refine_primitives": ("env3d_torch.primitives.refine", "refine_primitives"),
    "primitive_residuals": ("env3d_torch.primitives.refine", "primitive_residuals"),
    "tune_surrogate": ("env3d_torch.tuning.surrogate", "tune_surrogate"),
    "Pipeline": ("env3d_torch.pipeline", "Pipeline"),
    "FrameOutput": ("env3d_torch.pipeline", "FrameOutput"),
    "render_scene": ("env3d_torch.data.synthetic", "render_scene"),
    "make_preset": ("env3d_torch.data.synthetic", "make_preset"),
    "render_sequence": ("env3d_torch.data.synthetic", "render_sequence"),
    "structured_light_noise": ("env3d_torch.data.synthetic", "structured_light_noise"),
    "tof_sensor": ("env3d_torch.data.synthetic", "tof_sensor"),
    "trajectory": ("env3d_torch.data.synthetic", "trajectory"),
    "gt_segments": ("env3d_torch.data.synthetic", "gt_segments"),
    "write_tum_trajectory": ("env3d_torch.data.tum", "write_tum_trajectory"),
    "read_tum_trajectory": ("env3d_torch.data.tum", "read_tum_trajectory"),
    "PointMap": ("env3d_torch.maps", "PointMap"),
    "GeometricMap": ("env3d_torch.maps", "GeometricMap"),
    "HybridMap": ("env3d_torch.maps", "HybridMap"),
    "encode_changes": ("env3d_torch.maps", "encode_changes"),
    "apply_changes": ("env3d_torch.maps", "apply_changes"),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    if name == "eval":
        import importlib

        return importlib.import_module("env3d_torch.eval")
    raise AttributeError(f"module 'env3d_torch' has no attribute {name!r}")
