"""Monge patches: a surface seen along one axis as a height map z = h(u, v) on a regular grid.

Heights come from orthographic ray casting (open3d RaycastingScene, via `MeshQuery`): one ray per
pixel centre from above the mesh along -axis, first hit. For a crown aligned with its occlusal
direction as axis this is the occlusal surface.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from .distances import MeshQuery, as_trimesh


@dataclass
class HeightMap:
    """Heights of a surface over a regular grid in the plane normal to ``axis``.

    Pixel (row r, column c) has its centre at in-plane coordinates
    ``(u, v) = origin + pixel_size * (c, r)``; its 3D surface point is
    ``frame @ (u, v, heights[r, c])``.

    Attributes
    ----------
    heights : (rows, cols) float ndarray
        Coordinate of the first hit along ``axis`` (mm, measured from the world origin); NaN where
        the mask is False.
    mask : (rows, cols) bool ndarray
        True where the ray hit the surface.
    pixel_size : float
        Grid spacing (mm), the same along u and v.
    origin : (2,) ndarray
        (u, v) of the centre of pixel [0, 0] (mm).
    axis : (3,) ndarray
        Unit viewing direction reversed: rays travel along -axis.
    frame : (3, 3) ndarray
        Columns u, v, axis: a right-handed orthonormal frame.
    params : dict
    """

    heights: np.ndarray
    mask: np.ndarray
    pixel_size: float
    origin: np.ndarray
    axis: np.ndarray
    frame: np.ndarray
    params: dict = field(default_factory=dict)

    def pixel_uv(self) -> np.ndarray:
        """(rows, cols, 2) in-plane coordinates of all pixel centres."""
        rows, cols = self.heights.shape
        c, r = np.meshgrid(np.arange(cols), np.arange(rows))
        return self.origin + self.pixel_size * np.stack([c, r], axis=-1)

    def points(self) -> np.ndarray:
        """(n_valid, 3) surface points of the valid pixels, row-major order."""
        uv = self.pixel_uv()[self.mask]
        return np.column_stack([uv, self.heights[self.mask]]) @ self.frame.T


def viewing_frame(axis, u_hint=None) -> np.ndarray:
    """Right-handed orthonormal frame (columns u, v, axis) for a viewing axis.

    u is `u_hint` (or the world axis least parallel to `axis`, x first on ties) with its component
    along `axis` removed, so axis=(0, 0, 1) gives u = x, v = y.
    """
    w = np.asarray(axis, dtype=np.float64)
    if w.shape != (3,) or not np.linalg.norm(w) > 0:
        raise ValueError(f"axis: expected a non-zero 3-vector, got {axis!r}")
    w = w / np.linalg.norm(w)
    u = np.eye(3)[int(np.argmin(np.abs(w)))] if u_hint is None else np.asarray(u_hint, float)
    u = u - (u @ w) * w
    if not np.linalg.norm(u) > 1e-9:
        raise ValueError(f"u_hint: {u_hint!r} is parallel to axis {axis!r}")
    u /= np.linalg.norm(u)
    return np.column_stack([u, np.cross(w, u), w])


def _kept_vertices(meshes, frame: np.ndarray, min_height) -> np.ndarray:
    """Vertices of `meshes` in `frame` coordinates, those below `min_height` left out."""
    local = np.vstack([np.asarray(as_trimesh(m).vertices, dtype=np.float64) @ frame for m in meshes])
    if min_height is not None:
        local = local[local[:, 2] >= min_height]
        if len(local) == 0:
            raise ValueError(f"min_height: no surface at or above {min_height} mm along the axis")
    return local


def covering_grid(meshes, frame: np.ndarray, shape, pixel_size=None, min_height=None):
    """``(pixel_size, origin)`` of the grid centred on the projections of `meshes` along
    ``frame[:, 2]`` (above `min_height`); the default pixel size just covers them all.

    One grid for a whole group: every member's height map then has the same pixels.
    """
    rows, cols = (int(n) for n in shape)
    local = _kept_vertices(meshes, frame, min_height)
    low, high = local[:, :2].min(axis=0), local[:, :2].max(axis=0)
    if pixel_size is None:
        pixel_size = float(max((high[0] - low[0]) / cols, (high[1] - low[1]) / rows))
    origin = 0.5 * (low + high) - 0.5 * float(pixel_size) * np.array([cols - 1, rows - 1])
    return float(pixel_size), origin


def height_map(mesh: trimesh.Trimesh, axis=(0.0, 0.0, 1.0), shape=(100, 100), pixel_size=None,
               origin=None, u_hint=None, min_height=None) -> HeightMap:
    """Orthographic height map of `mesh` seen from above along -`axis`.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Surface in mm, normally already aligned (e.g. by `shapemodel.align.align_group`) so that
        all maps of a group share one grid.
    axis : 3-vector
        Height direction (occlusal direction for crowns).
    shape : (rows, cols)
        Grid size; 100 x 100 by default.
    pixel_size : float, optional
        Grid spacing in mm. Default: the smallest square pixel for which the grid covers the
        mesh's projected bounding box.
    origin : (u, v), optional
        In-plane coordinates of pixel [0, 0]'s centre. Default: grid centred on the projection.
    u_hint : 3-vector, optional
        Direction of the grid's column axis (see `viewing_frame`).
    min_height : float, optional
        Keep only the surface at or above this height (mm along `axis`), e.g. a crown above its
        cervical line: lower hits (roots seen beside the crown) are left out of the mask, and the
        default grid covers only the kept part.

    Returns
    -------
    HeightMap
    """
    mesh = as_trimesh(mesh)
    rows, cols = (int(n) for n in shape)
    if rows < 2 or cols < 2:
        raise ValueError(f"shape: need at least 2 x 2 pixels, got {shape!r}")
    frame = viewing_frame(axis, u_hint)
    local = _kept_vertices([mesh], frame, min_height)
    low, high = local.min(axis=0), local.max(axis=0)
    if pixel_size is None or origin is None:
        covering_size, covering_origin = covering_grid([mesh], frame, (rows, cols), pixel_size,
                                                       min_height)
        pixel_size = covering_size if pixel_size is None else pixel_size
        origin = covering_origin if origin is None else origin
    pixel_size = float(pixel_size)
    if not pixel_size > 0:
        raise ValueError(f"pixel_size: must be positive, got {pixel_size}")
    origin = np.asarray(origin, dtype=np.float64).reshape(2)

    c, r = np.meshgrid(np.arange(cols), np.arange(rows))
    uv = origin + pixel_size * np.stack([c.ravel(), r.ravel()], axis=1)
    top = high[2] + max(1.0, 0.1 * (high[2] - low[2]))
    starts = np.column_stack([uv, np.full(len(uv), top)]) @ frame.T
    t_hit, faces = MeshQuery(mesh).cast_rays(starts, np.tile(-frame[:, 2], (len(uv), 1)))
    heights = (top - t_hit).reshape(rows, cols)
    mask = (faces >= 0).reshape(rows, cols)
    if min_height is not None:
        mask &= heights >= min_height
    heights = np.where(mask, heights, np.nan)
    params = {"axis": frame[:, 2].tolist(), "shape": [rows, cols], "pixel_size_mm": pixel_size,
              "origin_uv_mm": origin.tolist(), "u_axis": frame[:, 0].tolist(),
              "min_height_mm": min_height}
    return HeightMap(heights=heights, mask=mask, pixel_size=pixel_size, origin=origin,
                     axis=frame[:, 2].copy(), frame=frame, params=params)


def height_map_to_mesh(hm: HeightMap) -> trimesh.Trimesh:
    """Triangulate the valid pixels of a height map (normals towards +axis).

    Each grid cell with four valid corners gives two triangles, a cell with three valid corners one;
    vertices are the valid pixels in row-major order (as `HeightMap.points`).
    """
    mask = np.asarray(hm.mask, dtype=bool)
    if mask.ndim != 2 or mask.shape != hm.heights.shape:
        raise ValueError(f"hm: mask shape {mask.shape} does not match heights {hm.heights.shape}")
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(mask.sum())
    # Cell corners counter-clockwise in (u, v): (r, c), (r, c+1), (r+1, c+1), (r+1, c).
    a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
    c, d = index[1:, 1:].ravel(), index[1:, :-1].ravel()
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    triangles = [np.column_stack([a, b, c])[full], np.column_stack([a, c, d])[full]]
    for corners in ([a, b, c], [a, c, d], [a, b, d], [b, c, d]):
        only_three = ~full & np.all([k >= 0 for k in corners], axis=0)
        triangles.append(np.column_stack(corners)[only_three])
    faces = np.vstack(triangles)
    if len(faces) == 0:
        raise ValueError("hm: no grid cell has three valid corners; nothing to triangulate")
    return trimesh.Trimesh(hm.points(), faces, process=False)
