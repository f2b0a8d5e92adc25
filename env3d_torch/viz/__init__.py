"""Small visualisation helpers (label overlays, normal images)."""
from .images import label_image, normal_image

__all__ = ["label_image", "normal_image"]
