"""Hybrid environment model: point map (voxel grid), geometric map (planes, cylinders) and
differential transfer to a remote operator (SPEC 4.7, 4.8)."""
from .point_map import PointMap, pack_keys, unpack_keys, voxelize
from .geometric_map import GeometricMap, MapEntry, Polygon3D, fuse_planes, fuse_cylinders, plane_basis
from .transfer import apply_changes, decode_message, encode_changes, encode_point_delta
from .hybrid import HybridMap

__all__ = [
    "PointMap", "pack_keys", "unpack_keys", "voxelize",
    "GeometricMap", "MapEntry", "Polygon3D", "fuse_planes", "fuse_cylinders", "plane_basis",
    "encode_changes", "encode_point_delta", "apply_changes", "decode_message", "HybridMap",
]
