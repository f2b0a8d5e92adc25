"""Datasets: synthetic labelled scenes and readers for real data."""
from .io import data_root, read_depth_file, read_color_file, read_png16, read_pcd_organized  # noqa: F401
