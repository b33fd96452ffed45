"""Tetrahedral meshes: structured boxes for validation, and tooth models (see `tooth_model`)."""
from __future__ import annotations

import numpy as np

# Kuhn subdivision of the unit cube (corner index = i + 2j + 4k) into six tets along the main
# diagonal 0-7; every cube is cut the same way, so neighbouring cubes share face diagonals.
_KUHN = ((0, 1, 3, 7), (0, 3, 2, 7), (0, 2, 6, 7), (0, 6, 4, 7), (0, 4, 5, 7), (0, 5, 1, 7))


def orient_positive(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Swap two corners of every negatively oriented tet4 (returns a new array)."""
    from .model import tet_signed_volumes

    tets = np.array(tets, copy=True)
    neg = tet_signed_volumes(nodes, tets) < 0
    tets[neg, 1], tets[neg, 2] = tets[neg, 2].copy(), tets[neg, 1].copy()
    return tets


def structured_box(size=(1.0, 1.0, 1.0), shape=(2, 2, 2), origin=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A box [origin, origin + size] (mm) cut into shape = (nx, ny, nz) cubes of six tets each.

    Returns (nodes (n, 3), tets (6 nx ny nz, 4)) with positive orientation; node (i, j, k) has
    index i + (nx+1) (j + (ny+1) k).
    """
    nx, ny, nz = (int(s) for s in shape)
    if min(nx, ny, nz) < 1:
        raise ValueError(f"structured_box: shape {shape} needs at least one cell per axis")
    axes = [np.linspace(o, o + s, n + 1) for o, s, n in zip(origin, size, (nx, ny, nz))]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    nodes = np.column_stack([x.ravel(), y.ravel(), z.ravel()])

    def index(i, j, k):
        return i + (nx + 1) * (j + (ny + 1) * k)

    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    corners = np.stack([index(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)) for c in range(8)], axis=1)
    tets = np.concatenate([corners[:, list(t)] for t in _KUHN])
    return nodes, orient_positive(nodes, tets)
