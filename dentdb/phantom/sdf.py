"""Signed-distance primitives and exact distance to triangle meshes.

All functions take points as an ``(N, 3)`` float array in mm and return ``(N,)`` arrays, negative
inside. The primitives (sphere, round cone, rounded box) are exact Euclidean signed distances; the
smooth union of two exact distances is exact away from the blend zone (width ``k``) and
a close bound inside it. :func:`redistance` turns such a blended function into a first-order
accurate distance near its zero level set, and :class:`MeshDistance` gives exact distances to a
fine reference surface where a test needs them anywhere.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "sphere", "round_cone", "rounded_box", "smooth_min", "redistance",
    "MeshDistance", "point_triangle_distance",
]


def sphere(p: np.ndarray, centre, radius: float) -> np.ndarray:
    """Exact signed distance to a sphere."""
    q = p - np.asarray(centre, dtype=float)
    return np.sqrt(np.einsum("ij,ij->i", q, q)) - radius


def round_cone(p: np.ndarray, a, b, ra: float, rb: float) -> np.ndarray:
    """Exact signed distance to the convex hull of two spheres (a, ra) and (b, rb).

    A tapered capsule: the shape of a root or a root canal. Closed form of I. Quilez's round cone.
    """
    a = np.asarray(a, dtype=float)
    ba = np.asarray(b, dtype=float) - a
    l2 = float(ba @ ba)
    rr = ra - rb
    a2 = l2 - rr * rr
    pa = p - a
    y = pa @ ba
    z = y - l2
    v = pa * l2 - y[:, None] * ba
    x2 = np.einsum("ij,ij->i", v, v)
    y2 = y * y * l2
    z2 = z * z * l2
    k = np.sign(rr) * rr * rr * x2
    d_body = (np.sqrt(np.maximum(x2 * a2 / l2, 0.0)) + y * rr) / l2 - ra
    d_b = np.sqrt(x2 + z2) / l2 - rb
    d_a = np.sqrt(x2 + y2) / l2 - ra
    return np.where(np.sign(z) * a2 * z2 > k, d_b, np.where(np.sign(y) * a2 * y2 < k, d_a, d_body))


def rounded_box(p: np.ndarray, centre, half_extent, radius: float) -> np.ndarray:
    """Exact signed distance to an axis-aligned box with edges rounded by ``radius``."""
    q = np.abs(p - np.asarray(centre, dtype=float)) - (np.asarray(half_extent, dtype=float) - radius)
    qp = np.maximum(q, 0.0)
    outside = np.sqrt(np.einsum("ij,ij->i", qp, qp))
    # column-wise maxima: a reduction along a length-3 axis is slow in numpy
    inside = np.minimum(np.maximum(np.maximum(q[:, 0], q[:, 1]), q[:, 2]), 0.0)
    return outside + inside - radius


def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (smooth union) with blend width ``k`` mm."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def redistance(func, p: np.ndarray, values: np.ndarray, step: float = 1e-3) -> np.ndarray:
    """First-order distance ``f / |grad f|`` from a near-distance implicit function.

    Parameters
    ----------
    func : callable
        ``func(points (N, 3)) -> (N,)`` implicit function, zero on the surface.
    p : ndarray, shape (N, 3)
        Points, near the surface (the correction is first order in ``f``).
    values : ndarray, shape (N,)
        ``func(p)``, already computed.
    step : float
        Central-difference step in mm.

    Returns
    -------
    ndarray, shape (N,)
        Signed distance estimates; exact for an exact distance function (``|grad f| = 1``) and
        corrected to first order where a smooth union scales the gradient.
    """
    grad_sq = np.zeros(len(p))
    for axis in range(3):
        dp = np.zeros(3)
        dp[axis] = step
        grad_sq += ((func(p + dp) - func(p - dp)) / (2 * step)) ** 2
    return values / np.maximum(np.sqrt(grad_sq), 1e-6)


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance from points ``p`` to triangles ``(a, b, c)`` (all ``(N, 3)``).

    Closest point by Voronoi regions of the triangle (Ericson, Real-Time Collision Detection, 5.1.5).
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = vb / denom
        w = vc / denom
        closest = a + ab * v[:, None] + ac * w[:, None]  # interior of the face
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    cases = [
        ((d1 <= 0) & (d2 <= 0), a),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t_ab[:, None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t_ac[:, None]),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + (c - b) * t_bc[:, None]),
    ]
    done = np.zeros(len(p), dtype=bool)
    result = closest.copy()
    for mask, point in cases:
        sel = mask & ~done
        result[sel] = point[sel]
        done |= sel
    return np.linalg.norm(p - result, axis=1)


class MeshDistance:
    """Exact unsigned distance to a triangle mesh, signed by an implicit inside test.

    Candidate faces are the ``k`` faces with the nearest centroids; on a fine, near-uniform mesh
    (marching cubes) the closest face is always among them.

    Parameters
    ----------
    vertices : ndarray, shape (V, 3)
    faces : ndarray, shape (F, 3)
    inside : callable, optional
        ``inside(points) -> bool array``; without it the distance is unsigned.
    k : int
        Number of candidate faces per query point.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, inside=None, k: int = 12):
        self.triangles = np.asarray(vertices, dtype=float)[np.asarray(faces)]
        self.tree = cKDTree(self.triangles.mean(axis=1))
        self.inside = inside
        self.k = min(k, len(self.triangles))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        _, idx = self.tree.query(pts, k=self.k)
        idx = idx.reshape(len(pts), -1)
        rep = np.repeat(pts, idx.shape[1], axis=0)
        tri = self.triangles[idx.ravel()]
        dist = point_triangle_distance(rep, tri[:, 0], tri[:, 1], tri[:, 2]).reshape(idx.shape).min(axis=1)
        if self.inside is not None:
            dist = np.where(self.inside(pts), -dist, dist)
        return dist.reshape(np.shape(points)[:-1])
