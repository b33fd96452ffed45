"""Coarse-to-fine sampling of an implicit function on a regular grid."""
from __future__ import annotations

import numpy as np

__all__ = ["sample_grid"]


def _upsample_linear(values: np.ndarray, axis: int, n: int, factor: int) -> np.ndarray:
    """Linear interpolation along one axis onto ``n`` points ``factor`` times denser."""
    pos = np.arange(n) / factor
    i0 = np.minimum(pos.astype(int), values.shape[axis] - 2)
    w = (pos - i0).astype(np.float32)
    shape = [1] * values.ndim
    shape[axis] = n
    w = w.reshape(shape)
    return np.take(values, i0, axis=axis) * (1 - w) + np.take(values, i0 + 1, axis=axis) * w


def sample_grid(func, lo, shape, step: float, coarse: int = 4, levels=(0.0, 0.0)) -> np.ndarray:
    """Values of a 1-Lipschitz implicit function on a grid, exact only near the levels of interest.

    The function is evaluated on a grid ``coarse`` times coarser; fine points are evaluated exactly
    in coarse cells that a level set in ``levels`` can reach (a corner value within one cell diagonal
    of the range) and filled by trilinear interpolation elsewhere.

    Parameters
    ----------
    func : callable
        ``func(points (N, 3)) -> (N,)``, negative inside, changing at most 1 per mm.
    lo : array_like, shape (3,)
        Coordinates (x, y, z) of grid point ``[0, 0, 0]``.
    shape : tuple of 3 ints
        Number of points along x, y, z.
    step : float
        Grid step in mm.
    coarse : int
        Coarsening factor.
    levels : (float, float)
        Range of function values whose level sets must be exact (e.g. ``(-t, 0)`` for the surface
        and an offset surface ``t`` inside).

    Returns
    -------
    ndarray, shape ``shape``, float32
        Indexed ``[ix, iy, iz]``.
    """
    lo = np.asarray(lo, dtype=float)
    shape = tuple(int(n) for n in shape)
    nc = [(n - 1) // coarse + 2 for n in shape]
    axes_c = [lo[a] + step * coarse * np.arange(nc[a]) for a in range(3)]
    pts_c = np.stack(np.meshgrid(*axes_c, indexing="ij"), axis=-1).reshape(-1, 3)
    vals_c = func(pts_c).reshape(nc).astype(np.float32)
    out = vals_c
    for axis, n in enumerate(shape):
        out = _upsample_linear(out, axis, n, coarse)
    # A coarse cell needs exact values when any corner is within one cell diagonal of the surface.
    reach = step * coarse * np.sqrt(3.0) * 1.05
    near_c = (vals_c > levels[0] - reach) & (vals_c < levels[1] + reach)
    near_cell = np.zeros([n - 1 for n in nc], dtype=bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                near_cell |= near_c[dx:dx + nc[0] - 1, dy:dy + nc[1] - 1, dz:dz + nc[2] - 1]
    cells = np.argwhere(near_cell)
    if len(cells) == 0:
        return out
    offsets = np.stack(np.meshgrid(*[np.arange(coarse)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = (cells[:, None, :] * coarse + offsets[None]).reshape(-1, 3)
    idx = idx[np.all(idx < np.asarray(shape), axis=1)]
    out[idx[:, 0], idx[:, 1], idx[:, 2]] = func(lo + step * idx)
    return out
