"""Geometric primitives: closed-form plane / cylinder fits and differentiable robust refinement.

Entry point: :func:`refine_primitives` (``env3d_torch.refine_primitives``).
"""
from .plane import fit_plane, plane_residuals, tangent_basis, weighted_mean, weighted_scatter
from .cylinder import angular_coverage, cylinder_axis_from_normals, cylinder_residuals, fit_circle, fit_cylinder
from .losses import kinect_sigma, mad_scale, robust_rho, robust_weight
from .refine import gather_segment_points, primitive_residuals, refine_cylinders, refine_planes, refine_primitives

__all__ = [
    "fit_plane", "plane_residuals", "tangent_basis", "weighted_mean", "weighted_scatter",
    "angular_coverage", "cylinder_axis_from_normals", "cylinder_residuals", "fit_circle", "fit_cylinder",
    "kinect_sigma", "mad_scale", "robust_rho", "robust_weight",
    "gather_segment_points", "primitive_residuals", "refine_cylinders", "refine_planes", "refine_primitives",
]
