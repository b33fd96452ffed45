"""Synthetic CBCT specimens with exact ground truth (see :mod:`dentdb.phantom.anatomy` for the teeth)."""
from .anatomy import (PARAM_NAMES, PARAM_TABLE, STRUCTURES, TOOTH_TYPES, sample_tooth_params,
                      tooth_landmarks, tooth_mesh, tooth_signed_distance)

__all__ = [
    "PARAM_NAMES", "PARAM_TABLE", "STRUCTURES", "TOOTH_TYPES", "sample_tooth_params",
    "tooth_landmarks", "tooth_mesh", "tooth_signed_distance",
]
