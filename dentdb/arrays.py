"""Memory-lean helpers for volume-sized arrays (a clinical scan has 10^8-10^9 voxels)."""
from __future__ import annotations

import numpy as np

__all__ = ["bincount"]


def bincount(values: np.ndarray, minlength: int, chunk: int = 1 << 22) -> np.ndarray:
    """``np.bincount(values.ravel(), minlength=minlength)[:minlength]`` in chunks.

    ``np.bincount`` first converts its input to int64: 8 bytes a voxel for a uint8 or int32
    volume. Chunks keep that copy small; values at or above ``minlength`` are not counted.
    """
    flat = values.reshape(-1)
    counts = np.zeros(minlength, np.int64)
    for start in range(0, flat.size, chunk):
        part = np.bincount(flat[start : start + chunk], minlength=minlength)
        counts += part[:minlength]
    return counts
